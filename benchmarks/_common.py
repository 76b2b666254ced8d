"""Helpers shared by the benchmark scripts (imported as ``_common`` from benchmarks/)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ccmbrl._atomic import atomic_open

#: Where every benchmark writes its JSON figures (git-ignored).
RESULTS = Path(__file__).resolve().parent / "results"


def write_result(topic: str, data: Any, indent: int = 1) -> Path:
    """Write ``data`` as JSON to ``benchmarks/results/<topic>.json``, atomically.

    :param topic: the benchmark's topic (``bench_<topic>.py``)
    :param data: JSON-serialisable figures
    :param indent: JSON indentation
    :return: the path written
    """
    path = RESULTS / f"{topic}.json"
    with atomic_open(path) as f:
        json.dump(data, f, indent=indent)
    return path
