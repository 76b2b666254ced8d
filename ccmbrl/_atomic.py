"""Atomic file writes: the one place where ccmbrl writes a file under a temporary name and renames.

A reader never sees a half-written file: the data goes to a temporary file in the destination's
folder (same filesystem, so the rename is atomic), which is flushed to disk (``fsync``) and then
replaces the destination only once it is complete; on any error the temporary file is removed and
the destination is left as it was. A process killed mid-write leaves at most a temporary file whose
name carries the writer's process id (``.<name>.tmp-<pid>-<random>``);
:func:`remove_stale_leftovers` removes those of dead writers.

The same module holds the integrity helper :func:`payload_digest` (BLAKE2b of a checkpoint's
tensors and values), stored in files and checked on load.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

#: Leftovers without a process id in their name (written by older ccmbrl versions) count as stale
#: once untouched for this long.
STALE_AFTER_S = 3600.0

#: Hash used for every integrity check (fast in software, in Python's standard library).
DIGEST = "blake2b"

#: Where a leftover's name carries its writer's process id: ``.x.tmp-<pid>-…``, ``v-<pid>-…``,
#: ``…_pid<pid>_…``.
_PID_RE = re.compile(r"(?:\btmp-|\bold-|^v-|_pid)(\d+)[-_]")


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's (or a folder's) content to disk; a no-op where the OS does not support it.

    :param path: file or folder
    """
    flags = os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) if Path(path).is_dir() else os.O_RDONLY
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # e.g. folders on some filesystems
    finally:
        os.close(fd)


def temp_name(name: str, kind: str = "tmp") -> str:
    """A hidden sibling name ``.<name>.<kind>-<pid>-<random>`` for work in progress.

    :param name: the destination's file or folder name
    :param kind: ``"tmp"`` (being written) or ``"old"`` (being removed)
    :return: the name (no folder)
    """
    return f".{name}.{kind}-{os.getpid()}-{os.urandom(4).hex()}"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    For writers that want a file name (``fig.savefig``, ``torch.save``), not a file object. The
    file is flushed to disk before the rename, so even a power loss leaves the old or the new file.
    Temporary files of killed writers of the same destination are removed first.

    :param path: destination
    :param suffix: suffix of the temporary name (some writers pick the format from it)
    :return: a context manager yielding the temporary path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_leftovers(path.parent, [f".{glob.escape(path.name)}.tmp-*"])  # killed writers'
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=temp_name(path.name) + ".", suffix=suffix or ".tmp"
    )
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results are meant to be shared
        fsync_path(tmp)
        os.replace(tmp, path)
        fsync_path(path.parent)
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


# -- leftovers of killed writers -------------------------------------------------------------------
def pid_alive(pid: int) -> bool:
    """Whether a process with this id runs on this machine (conservatively ``True`` if unsure).

    :param pid: process id
    :return: ``False`` only when the process certainly does not exist
    """
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # e.g. another user's process: it exists
    return True


def _newest_mtime(path: Path) -> float:
    newest = path.lstat().st_mtime
    if path.is_dir() and not path.is_symlink():
        for child in path.iterdir():
            with contextlib.suppress(OSError):
                newest = max(newest, child.lstat().st_mtime)
    return newest


def is_stale(
    path: str | os.PathLike, keep: Iterable[str] = (), max_age: float | None = None
) -> bool:
    """Whether a leftover temporary file or folder can be removed safely.

    Stale: its name carries the id of a process that no longer runs, or (names without an id,
    from older versions) nothing in it changed for :data:`STALE_AFTER_S` seconds; with
    ``max_age``, also anything untouched for that many seconds, whatever its name.

    :param path: the leftover
    :param keep: names never considered stale
    :param max_age: seconds after which even a live process's leftover counts as stale
    :return: ``True`` if removing it cannot disturb a running writer
    """
    path = Path(path)
    if path.name in set(keep):
        return False
    match = _PID_RE.search(path.name)
    try:
        age = time.time() - _newest_mtime(path)
        if match is not None:
            return not pid_alive(int(match.group(1))) or (max_age is not None and age > max_age)
        return age > STALE_AFTER_S
    except OSError:
        return False  # vanished or unreadable: leave it to its owner


def remove_path(path: str | os.PathLike) -> None:
    """Remove a file or a folder tree, ignoring one that is already gone.

    :param path: what to remove
    """
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def remove_stale_leftovers(
    folder: str | os.PathLike,
    patterns: Iterable[str],
    keep: Iterable[str] = (),
    max_age: float | None = None,
) -> list[Path]:
    """Remove the leftovers of killed writers matching glob ``patterns`` in ``folder``.

    :param folder: where to look
    :param patterns: glob patterns, e.g. ``[".data.tmp-*", ".data.old-*"]``
    :param keep: names never removed
    :param max_age: see :func:`is_stale`
    :return: the paths removed
    """
    folder, keep = Path(folder), set(keep)
    removed = []
    if not folder.is_dir():
        return removed
    for pattern in patterns:
        for candidate in folder.glob(pattern):
            if is_stale(candidate, keep, max_age):
                remove_path(candidate)
                removed.append(candidate)
    return removed


# -- integrity -------------------------------------------------------------------------------------
def payload_digest(obj: Any) -> str:
    """BLAKE2b hex digest of a nested structure of dicts, lists, tensors and plain values.

    Dict keys are visited sorted, floats by their exact ``repr``, tensors by dtype, shape and bytes:
    equal structures give equal digests, and one flipped bit anywhere changes it.

    :param obj: e.g. a checkpoint payload (without its own checksum entry)
    :return: the hex digest
    """
    import torch

    h = hashlib.new(DIGEST)

    def walk(x: Any, key: str) -> None:
        if isinstance(x, torch.Tensor):
            t = x.detach().cpu().contiguous()
            h.update(f"{key}|T|{t.dtype}|{tuple(t.shape)}|".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(x, dict):
            h.update(f"{key}|D{len(x)}|".encode())
            for k in sorted(x, key=lambda k: (type(k).__name__, str(k))):
                walk(x[k], f"{key}/{type(k).__name__}:{k}")
        elif isinstance(x, (list, tuple)):
            h.update(f"{key}|L{len(x)}|".encode())
            for i, v in enumerate(x):
                walk(v, f"{key}/{i}")
        else:
            h.update(f"{key}|{type(x).__name__}|{x!r}|".encode())

    walk(obj, "")
    return h.hexdigest()
