"""Atomic file writes: the one place where ccmbrl writes a file under a temporary name and renames.

A reader never sees a half-written file: the data goes to a temporary file in the destination's
folder (same filesystem, so the rename is atomic), which replaces the destination only once it is
complete; on any error the temporary file is removed and the destination is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    For writers that want a file name (``fig.savefig``, ``torch.save``), not a file object.

    :param path: destination
    :param suffix: suffix of the temporary name (some writers pick the format from it)
    :return: a context manager yielding the temporary path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix or ".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results are meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; rename it onto ``path`` on success.

    :param path: destination
    :param mode: ``"w"`` (text, UTF-8) or ``"wb"``
    :return: a context manager yielding the open file
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode={mode!r} is not a write mode: use 'w' or 'wb'")
    with atomic_path(path) as tmp:
        encoding = "utf-8" if mode == "w" else None
        with open(tmp, mode, encoding=encoding) as f:
            yield f


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically.

    :param path: destination
    :param text: content
    :return: the path written
    """
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)
