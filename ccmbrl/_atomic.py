"""Atomic file writes: the one place where ccmbrl writes a file under a temporary name and renames.

A reader never sees a half-written file: the data goes to a temporary file in the destination's
folder (same filesystem, so the rename is atomic), which is flushed to disk (``fsync``) and then
replaces the destination only once it is complete; on any error the temporary file is removed and
the destination is left as it was.

Work in progress is owned through a lock, never through a process id: for the whole life of an
in-progress file or folder ``<name>``, its writer holds an exclusive ``flock`` on the hidden
sibling lock file ``.<name>.lock`` (:class:`OwnerLock`). The kernel drops the lock when the writer
exits or is killed, so :func:`remove_stale_leftovers` removes a leftover only once it can take
that lock itself (non-blocking): its writer is gone, in whatever PID namespace (container) it ran,
since ``flock`` works across namespaces on one filesystem. Process ids are never read, so a writer
whose pid another process cannot see is never mistaken for a dead one. Leftovers without a lock
file (names of older ccmbrl versions) count as stale only once untouched for
:data:`STALE_AFTER_S` seconds.

The same module holds the integrity helper :func:`payload_digest` (BLAKE2b of a checkpoint's
tensors and values), stored in files and checked on load.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

try:
    import fcntl
except ImportError:  # not POSIX: no locks, so leftovers are removed by age only
    fcntl = None  # type: ignore[assignment]

#: Leftovers without a lock file (written by older ccmbrl versions, or on a filesystem without
#: ``flock``) count as stale once untouched for this long.
STALE_AFTER_S = 3600.0

#: Hash used for every integrity check (fast in software, in Python's standard library).
DIGEST = "blake2b"

#: Suffix of the lock file ``.<name>.lock`` that the writer of ``<name>`` holds.
LOCK_SUFFIX = ".lock"

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)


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
    """A hidden sibling name ``.<name>.<kind>-<random>`` for work in progress.

    The name carries no process id: ownership is the lock of :class:`OwnerLock`.

    :param name: the destination's file or folder name
    :param kind: ``"tmp"`` (being written) or ``"old"`` (being removed)
    :return: the name (no folder)
    """
    return f".{name}.{kind}-{os.urandom(8).hex()}"


# -- ownership of work in progress ----------------------------------------------------------------
def lock_path(path: str | os.PathLike) -> Path:
    """The lock file of an in-progress file or folder: its hidden sibling ``.<name>.lock``.

    :param path: the in-progress file or folder
    :return: the lock file's path
    """
    path = Path(path)
    return path.with_name(f".{path.name}{LOCK_SUFFIX}")


def _same_file(path: Path, fd: int) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (not removed or replaced)."""
    try:
        st, mine = os.lstat(path), os.fstat(fd)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (mine.st_dev, mine.st_ino)


class OwnerLock:
    """An exclusive ``flock`` on the lock file of an in-progress path, held by its writer.

    Take it (:meth:`acquire`, or ``with OwnerLock.acquire(target):``) *before* creating
    ``target`` and release it only once ``target`` is complete (renamed into place) or removed:
    while it is held, :func:`remove_stale_leftovers` never removes ``target``. The lock goes with
    the process, so a killed writer's leftover becomes removable at once, whatever PID namespace
    it ran in.

    :param target: the in-progress file or folder
    :param fd: the open lock file
    """

    def __init__(self, target: Path, fd: int) -> None:
        self.target = target
        self.path = lock_path(target)
        self._fd: int | None = fd

    @classmethod
    def acquire(cls, target: str | os.PathLike) -> OwnerLock:
        """Create ``target``'s lock file and lock it (exclusive; waits only for a clean-up that
        holds it for an instant).

        :param target: the in-progress file or folder (not created here)
        :return: the held lock
        """
        target = Path(target)
        lock = lock_path(target)
        while True:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | _CLOEXEC | _NOFOLLOW, 0o644)
            if fcntl is None:
                return cls(target, fd)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
            except OSError:  # no flock on this filesystem: clean-up falls back to the age rule
                return cls(target, fd)
            if _same_file(lock, fd):
                return cls(target, fd)
            os.close(fd)  # a clean-up removed the file before we locked it: make a new one

    @property
    def held(self) -> bool:
        """Whether this lock has not been released yet."""
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if _same_file(self.path, fd):
                with contextlib.suppress(FileNotFoundError):
                    self.path.unlink()
        finally:
            os.close(fd)  # closing drops the flock

    def __enter__(self) -> OwnerLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:
        fd, self._fd = getattr(self, "_fd", None), None
        if fd is not None:  # never released: drop the lock but leave the file (target may live)
            with contextlib.suppress(OSError):
                os.close(fd)


def _claim(target: Path) -> tuple[str, int | None]:
    """Try to take the lock of ``target``'s writer, without waiting.

    :return: ``("claimed", fd)`` (the writer is gone; we hold its lock), ``("held", None)`` (a
        live writer holds it), ``("none", None)`` (no lock file) or ``("unknown", None)`` (the
        lock cannot be tested here)
    """
    lock = lock_path(target)
    fd = None
    for flags in (os.O_RDWR, os.O_RDONLY):  # NFS needs a writable file; another user's: read-only
        try:
            fd = os.open(lock, flags | _CLOEXEC | _NOFOLLOW)
            break
        except FileNotFoundError:
            return "none", None
        except OSError:
            continue
    if fd is None or fcntl is None:
        if fd is not None:
            os.close(fd)
        return "unknown", None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return "held", None
    except OSError:
        os.close(fd)
        return "unknown", None
    if not _same_file(lock, fd):  # released and re-created meanwhile: leave it to its owner
        os.close(fd)
        return "held", None
    return "claimed", fd


def _drop_claim(target: Path, fd: int) -> None:
    """Remove a claimed lock file and drop the lock."""
    try:
        if _same_file(lock_path(target), fd):
            with contextlib.suppress(OSError):  # gone, or another user's in a sticky folder
                lock_path(target).unlink()
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds.

    For writers that want a file name (``fig.savefig``, ``torch.save``), not a file object. The
    file is flushed to disk before the rename, so even a power loss leaves the old or the new file.
    The temporary file is owned through an :class:`OwnerLock` while it exists; temporary files of
    killed writers of the same destination are removed first.

    :param path: destination
    :param suffix: suffix of the temporary name (some writers pick the format from it)
    :return: a context manager yielding the temporary path
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_leftovers(path.parent, [f".{glob.escape(path.name)}.tmp-*"])  # killed writers'
    tmp = path.parent / f"{temp_name(path.name)}{suffix or '.tmp'}"
    with OwnerLock.acquire(tmp):
        os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | _CLOEXEC, 0o600))
        try:
            yield tmp
            os.chmod(tmp, 0o644)  # results are meant to be shared
            fsync_path(tmp)
            os.replace(tmp, path)
            fsync_path(path.parent)
        finally:
            if os.path.lexists(tmp):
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
def _newest_mtime(path: Path) -> float:
    newest = path.lstat().st_mtime
    if path.is_dir() and not path.is_symlink():
        for child in path.iterdir():
            with contextlib.suppress(OSError):
                newest = max(newest, child.lstat().st_mtime)
    return newest


def _old_enough(path: Path, max_age: float | None) -> bool:
    try:
        age = time.time() - _newest_mtime(path)
    except OSError:
        return False  # vanished or unreadable: leave it to its owner
    return age > (STALE_AFTER_S if max_age is None else max_age)


def _keep_names(keep: Iterable[str] | Callable[[], Iterable[str]]) -> set[str]:
    return set(keep() if callable(keep) else keep)


def is_stale(
    path: str | os.PathLike,
    keep: Iterable[str] | Callable[[], Iterable[str]] = (),
    max_age: float | None = None,
) -> bool:
    """Whether a leftover temporary file or folder can be removed safely (a snapshot: to remove
    one, use :func:`remove_stale_leftovers`, which holds the writer's lock while it removes).

    Stale: its lock file (:func:`lock_path`) exists and can be locked, so its writer is gone; or
    it has no lock file (older ccmbrl versions' names) and nothing in it changed for ``max_age``
    seconds (default :data:`STALE_AFTER_S`). A leftover whose lock a live writer holds is never
    stale, however old. Process ids are never consulted.

    :param path: the leftover
    :param keep: names never considered stale (or a callable returning them)
    :param max_age: seconds untouched after which a leftover *without a lock file* is stale
    :return: ``True`` if removing it cannot disturb a running writer
    """
    path = Path(path)
    if path.name in _keep_names(keep):
        return False
    state, fd = _claim(path)
    if fd is not None:
        os.close(fd)
    if state == "claimed":
        return True
    return state != "held" and _old_enough(path, max_age)


def remove_path(path: str | os.PathLike) -> None:
    """Remove a file or a folder tree (a symlink itself, never what it points to), ignoring one
    that is already gone.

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
    keep: Iterable[str] | Callable[[], Iterable[str]] = (),
    max_age: float | None = None,
) -> list[Path]:
    """Remove the leftovers of killed writers matching glob ``patterns`` in ``folder``.

    A leftover with a lock file is removed only while this process holds that lock (taken
    without waiting: a live writer's work is skipped, never waited for); one without a lock file
    by the age rule of :func:`is_stale`. Lock files whose leftover is gone (a writer killed just
    after renaming it into place) are removed too, under the same lock.

    :param folder: where to look
    :param patterns: glob patterns, e.g. ``[".data.tmp-*", ".data.old-*"]``
    :param keep: names never removed, or a callable returning them, called after the lock is
        taken (so a name that became current meanwhile is kept)
    :param max_age: see :func:`is_stale`
    :return: the paths removed (leftovers, not their lock files)
    """
    folder = Path(folder)
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for pattern in patterns:
        for candidate in sorted(folder.glob(pattern)):
            state, fd = _claim(candidate)
            if state == "held":
                continue
            try:
                if candidate.name in _keep_names(keep):
                    continue
                if fd is not None or _old_enough(candidate, max_age):
                    with contextlib.suppress(OSError):  # e.g. another user's, in a sticky /tmp
                        remove_path(candidate)
                    if not os.path.lexists(candidate):
                        removed.append(candidate)
            finally:
                if fd is not None:
                    _drop_claim(candidate, fd)
        for lock in folder.glob(f".{pattern}{LOCK_SUFFIX}"):  # locks without their leftover
            target = lock.with_name(lock.name[1 : -len(LOCK_SUFFIX)])
            if os.path.lexists(target):
                continue
            _, fd = _claim(target)
            if fd is not None:
                if not os.path.lexists(target):
                    _drop_claim(target, fd)
                else:
                    os.close(fd)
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
