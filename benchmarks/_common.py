"""Helpers shared by the benchmark scripts (imported as ``_common`` from benchmarks/)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

#: Where every benchmark writes its JSON figures (git-ignored).
RESULTS = Path(__file__).resolve().parent / "results"


def write_result(topic: str, data: Any, indent: int = 1) -> Path:
    """Write ``data`` as JSON to ``benchmarks/results/<topic>.json``, atomically.

    :param topic: the benchmark's topic (``bench_<topic>.py``)
    :param data: JSON-serialisable figures
    :param indent: JSON indentation
    :return: the path written
    """
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{topic}.json"
    fd, tmp = tempfile.mkstemp(dir=RESULTS, prefix=f".{topic}.json.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=indent)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
