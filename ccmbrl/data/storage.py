"""The on-disk format of a :class:`~ccmbrl.data.TransitionDataset`: writing, checking, mapping.

A saved dataset is a directory holding a JSON header (``ccmbrl_dataset.json``) and version
folders ``v-<random>/`` of raw C-order ``<key>.memmap`` files, one per array. The header names the
current version folder, holds every array's shape, dtype and checksum, and carries a checksum of
its own canonical content (``header_checksum``), so a damaged env id, space bound or ``dt`` is
refused on load. Saving writes a new version and then replaces the header atomically, so a reader
sees the old or the new dataset, never a half-written one; loading maps only the arrays the header
names, as raw bytes (nothing is unpickled), and refuses any other entry and any symbolic link
inside the folder. A version being written is owned through a lock (:class:`~ccmbrl._atomic.
OwnerLock`), never a process id, so concurrent writers in other PID namespaces never remove each
other's work. Version-2 datasets (no header checksum) and version-1 datasets (flat files next to
the header, no checksums) still load.
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import math
import os
import re
import stat
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
import xxhash
from tensordict import MemoryMappedTensor, TensorDict

from ccmbrl._atomic import (
    DIGEST,
    OwnerLock,
    atomic_write_text,
    fsync_path,
    remove_path,
    remove_stale_leftovers,
    temp_name,
)

HEADER_NAME = "ccmbrl_dataset.json"
FORMAT = "ccmbrl.TransitionDataset"
#: 3: a header checksum, lock-owned version folders ``v-<random>``; 2 (no header checksum,
#: ``v-<pid>-<random>``) and 1 (flat, no checksums) still load
FORMAT_VERSION = 3
#: hash of the array checksums of new datasets: xxHash's XXH3 (128 bits), a checksum against
#: damage, not tampering (as the header says of every checksum here), about 8x faster than
#: SHA-256 and 17x than BLAKE2b, so a verified load costs little more than reading the arrays
#: (figures: docs/reliability.md, benchmarks/bench_data.py)
ARRAY_DIGEST = "xxh3_128"
#: what a header may give: datasets of format 2 used BLAKE2b, early format-3 ones SHA-256
_HASHERS: dict[str, Any] = {
    "blake2b": hashlib.blake2b,
    "sha256": hashlib.sha256,
    "xxh3_128": xxhash.xxh3_128,
}
_ARRAY_DIGESTS = tuple(_HASHERS)
#: header key of the checksum over the header's canonical content (hash: ``DIGEST``)
HEADER_CHECKSUM = "header_checksum"
_FIELDS = (
    "obs", "action", "next_obs", "state", "next_state", "reward", "terminated", "prev_action",
)  # fmt: skip
_REQUIRED = ("obs", "action", "next_obs")
_WRITE_BYTES = 1 << 24  # bytes per write (and hash update) when saving
_PARALLEL_BYTES = 1 << 23  # verify arrays in threads when together larger than this
_LOAD_RETRIES = 5  # header re-reads when a concurrent save removes the version just read
_TD_META = "meta.json"  # tensordict's metadata in version-1 datasets (never read)
#: dtypes an array may have (a header naming another is refused)
_DTYPES: dict[str, torch.dtype] = {
    name: getattr(torch, name)
    for name in (
        "uint8", "int8", "int16", "int32", "int64", "bool",
        "float16", "bfloat16", "float32", "float64",
    )
}  # fmt: skip

_VERSION_RE = re.compile(r"v-[0-9a-f]{24}")  # format 3
_VERSION_GLOB = "v-" + "[0-9a-f]" * 24
_LEGACY_VERSION_RE = re.compile(r"v-\d+-[0-9a-f]+")  # format 2: the writer's pid in the name
#: lock files of saves in progress (a version folder, the header's temporary file)
_LOCK_RE = re.compile(
    r"\.(?:v-[0-9a-f]{24}|v-\d+-[0-9a-f]+|\.ccmbrl_dataset\.json\.tmp-[^/]+)\.lock"
)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_SYMLINK_FIX = (
    "a dataset's header, version folder and arrays must be regular files inside its folder (a "
    "link could map a file from elsewhere into it); copy the dataset with its files (cp -rL) or "
    "save it again"
)


def _is_version(name: Any, version: int | None = None) -> bool:
    """Whether ``name`` is a version folder's name (of format ``version``, or of any)."""
    if not isinstance(name, str):
        return False
    if version == 2:
        return bool(_LEGACY_VERSION_RE.fullmatch(name))
    if version == FORMAT_VERSION:
        return bool(_VERSION_RE.fullmatch(name))
    return bool(_VERSION_RE.fullmatch(name) or _LEGACY_VERSION_RE.fullmatch(name))


def header_digest(header: dict[str, Any]) -> str:
    """The checksum of a header's canonical content (every key but ``header_checksum``).

    Canonical: JSON with sorted keys, no spaces and ASCII escapes, so reformatting the file keeps
    the checksum while any change of a value (one flipped bit) alters it.

    :param header: a parsed header (plain JSON values)
    :return: ``"<hash>:<hex digest>"``
    """
    body = {k: v for k, v in header.items() if k != HEADER_CHECKSUM}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return f"{DIGEST}:{hashlib.new(DIGEST, text.encode('ascii')).hexdigest()}"


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def write_arrays(td: TensorDict, folder: Path) -> dict[str, str]:
    """Write every field as a raw C-order ``<key>.memmap`` file; return their checksums.

    :param td: the arrays
    :param folder: the version folder to create
    :return: ``{key: "<hash>:<hex digest>"}``
    """
    folder.mkdir()
    checksums = {}
    for key, value in td.items():
        if not isinstance(value, torch.Tensor) or key not in _FIELDS:
            raise TypeError(
                f"field {key!r} ({type(value).__name__}) cannot be saved: a dataset holds "
                f"only the tensors {_FIELDS}"
            )
        file = folder / f"{key}.memmap"
        h = _HASHERS[ARRAY_DIGEST]()
        with open(file, "wb") as f:
            rows = max(1, _WRITE_BYTES // max(1, value[:1].numel() * value.element_size()))
            for start in range(0, max(len(value), 1), rows):
                chunk = value[start : start + rows].detach().cpu().contiguous()
                raw = chunk.reshape(-1).view(torch.uint8).numpy()
                f.write(memoryview(raw))
                h.update(memoryview(raw))
            f.flush()
            os.fsync(f.fileno())
        os.chmod(file, 0o444)  # written once: loaded mappings are private (copy-on-write)
        checksums[key] = f"{ARRAY_DIGEST}:{h.hexdigest()}"
    fsync_path(folder)
    return checksums


def _enclosing_dataset(path: Path) -> Path | None:
    """The saved dataset whose folder holds ``path`` (at any depth), if any."""
    for parent in path.absolute().parents:
        if (parent / HEADER_NAME).is_file():
            return parent
    return None


def _finish_header(header: dict[str, Any], version: str, checksums: dict[str, str]) -> str:
    """Fill in the version folder, array checksums and header checksum; return the file text."""
    header["data_dir"], header["checksums"] = version, checksums
    header.pop(HEADER_CHECKSUM, None)
    header[HEADER_CHECKSUM] = header_digest(json.loads(json.dumps(header)))  # as read back
    return json.dumps(header, indent=1)


def write_dataset(path: Path, header: dict[str, Any], td: TensorDict) -> Path:
    """Write ``td``'s arrays and ``header`` to the directory ``path`` (see
    :meth:`TransitionDataset.save <ccmbrl.data.TransitionDataset.save>` for the guarantees).

    :param path: target directory
    :param header: the dataset's header; ``data_dir``, ``checksums`` and ``header_checksum``
        are filled in here
    :param td: the arrays
    :return: the directory written
    """
    json.dumps(header)  # fails early on non-JSON meta
    outer = _enclosing_dataset(path)
    if outer is not None:
        raise ValueError(
            f"{str(path)!r} is inside the saved dataset {str(outer)!r}, which may hold only its "
            "own header and version folders (it would no longer load): save to a path outside "
            "that folder"
        )
    if path.exists() and not (path / HEADER_NAME).is_file():
        raise ValueError(f"{str(path)!r} exists and is not a ccmbrl dataset: choose a new path")
    path.parent.mkdir(parents=True, exist_ok=True)
    name = glob.escape(path.name)
    remove_stale_leftovers(path.parent, [f".{name}.tmp-*", f".{name}.old-*"])
    version = f"v-{os.urandom(12).hex()}"
    if not path.exists():
        tmp = path.parent / temp_name(path.name)
        with OwnerLock.acquire(tmp):
            try:
                tmp.mkdir()
                text = _finish_header(header, version, write_arrays(td, tmp / version))
                with open(tmp / HEADER_NAME, "w", encoding="utf-8") as f:
                    f.write(text)
                    f.flush()
                    os.fsync(f.fileno())
                fsync_path(tmp)
                try:
                    os.rename(tmp, path)  # fails if another writer created path meanwhile
                    fsync_path(path.parent)
                    return path
                except OSError:
                    if not (path / HEADER_NAME).is_file():
                        raise
                # another writer created path meanwhile: switch their dataset to ours, as below
                with OwnerLock.acquire(path / version):
                    os.rename(tmp / version, path / version)
                    _switch(path, header, version)
                return path
            finally:
                if os.path.lexists(tmp):
                    remove_path(tmp)
    with OwnerLock.acquire(path / version):  # before the folder exists: never seen unowned
        _remove_leftovers(path)
        try:
            _finish_header(header, version, write_arrays(td, path / version))
        except BaseException:
            remove_path(path / version)
            raise
        _switch(path, header, version)
    return path


def _remove_leftovers(path: Path) -> None:
    """Remove what killed writers left in the dataset folder ``path``; never a live writer's."""

    def current() -> list[str]:  # re-read once a leftover's lock is taken: a switch may be newer
        data_dir = _current_data_dir(path)
        return [data_dir] if data_dir else []

    # a version folder of this format has a lock while it is written, so one whose lock is free
    # (or gone) is finished: removable unless it is the current one
    remove_stale_leftovers(path, [_VERSION_GLOB], keep=current, max_age=0.0)
    # older formats' names carry no lock: by age; temporaries of the header: by their lock
    remove_stale_leftovers(path, ["v-*", f".{HEADER_NAME}.tmp-*"], keep=current)
    for doomed in path.glob(".old-*"):  # versions being removed: finishing that is harmless
        remove_path(doomed)


def _switch(path: Path, header: dict[str, Any], version: str) -> None:
    """Replace the header atomically by ``header`` (naming ``version``); remove the old version."""
    old_header = _read_json(path / HEADER_NAME)
    try:
        atomic_write_text(path / HEADER_NAME, json.dumps(header, indent=1))
    except BaseException:
        remove_path(path / version)
        raise
    _remove_version(path, old_header, keep=version)


# --------------------------------------------------------------------------------------------
# Reading (no pickling anywhere)
# --------------------------------------------------------------------------------------------
def read_dataset(path: Path, *, verify: bool) -> tuple[TensorDict, dict[str, Any]]:
    """Map the arrays of the dataset at ``path`` and return them with its checked header.

    :param path: a directory written by :func:`write_dataset`
    :param verify: compare every array's checksum to the header's
    :return: ``(td, header)``; the TensorDict's tensors are memory-mapped
    """
    for attempt in range(_LOAD_RETRIES):
        header = _load_header(path)
        try:
            td = _map_arrays(path, header, verify=verify)
        except FileNotFoundError:
            # a concurrent save switched the header and removed the version we read it for
            if attempt == _LOAD_RETRIES - 1 or _read_json(path / HEADER_NAME) == header:
                raise ValueError(
                    f"{str(path)!r} lacks arrays its header names: the dataset is damaged, "
                    "save it again"
                ) from None
            continue
        break
    return td, header


def _read_json(file: Path) -> Any:
    try:
        return json.loads(file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _current_data_dir(path: Path) -> str | None:
    header = _read_json(path / HEADER_NAME)
    data_dir = header.get("data_dir") if isinstance(header, dict) else None
    return data_dir if _is_version(data_dir) else None


def _remove_version(path: Path, old_header: Any, keep: str) -> None:
    """Remove the arrays a replaced header named (a version folder, or version 1's flat files)."""
    if not isinstance(old_header, dict):
        return
    data_dir = old_header.get("data_dir")
    if _is_version(data_dir) and data_dir != keep:
        # renamed first, so a removal cut short leaves a ``.old-`` leftover the next save removes
        doomed = path / f".old-{os.urandom(8).hex()}"
        try:
            os.rename(path / data_dir, doomed)
        except OSError:
            return  # already gone (a concurrent save removed it)
        remove_path(doomed)
    elif old_header.get("format_version") == 1:
        names = [f"{k}.memmap" for k in old_header.get("arrays", {}) if k in _FIELDS]
        for name in [*names, _TD_META]:
            remove_path(path / name)


def _fail(path: Path, problem: str) -> ValueError:
    return ValueError(f"{str(path)!r} {problem}")


def _read_header_text(header_file: Path) -> str:
    """The header's text, refusing a symbolic link (also one swapped in meanwhile)."""
    if header_file.is_symlink():
        raise _fail(header_file, f"is a symbolic link: {_SYMLINK_FIX}")
    try:
        fd = os.open(header_file, os.O_RDONLY | _NOFOLLOW)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise _fail(header_file, f"is a symbolic link: {_SYMLINK_FIX}") from None
        raise
    with os.fdopen(fd, "rb") as f:
        data = f.read()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{str(header_file)!r} is corrupt ({e}): save the dataset again") from None


def _load_header(path: Path) -> dict[str, Any]:
    header_file = path / HEADER_NAME
    if not header_file.is_file() and not header_file.is_symlink():
        raise ValueError(
            f"{str(path)!r} is not a ccmbrl dataset (no {HEADER_NAME}): pass a directory "
            "written by TransitionDataset.save"
        )
    text = _read_header_text(header_file)
    try:
        header = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"{str(header_file)!r} is corrupt ({e}): save the dataset again") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{str(header_file)!r} is not a {FORMAT} header: wrong file")
    version = header.get("format_version")
    if isinstance(version, bool) or version not in (1, 2, FORMAT_VERSION):
        raise ValueError(
            f"{str(path)!r} has format_version={version!r}; this ccmbrl reads versions 1 to "
            f"{FORMAT_VERSION}: re-collect or convert the dataset"
        )
    n, arrays = header.get("n"), header.get("arrays")
    if (
        isinstance(n, bool)
        or not isinstance(n, int)
        or n < 0
        or not isinstance(arrays, dict)
        or any(k not in arrays for k in _REQUIRED)
    ):
        raise _fail(
            header_file, "lacks n or the obs/action/next_obs arrays: save the dataset again"
        )
    for key, spec in arrays.items():
        if key not in _FIELDS:
            raise _fail(
                header_file,
                f"names an array {key!r}; a dataset holds only {_FIELDS}: wrong or tampered file",
            )
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if (
            not isinstance(shape, list)
            or not shape
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)
            or shape[0] != n
        ):
            raise _fail(header_file, f"array {key!r} {spec!r} does not fit n={n}")
        if spec.get("dtype") not in _DTYPES:
            raise _fail(
                header_file,
                f"gives array {key!r} dtype={spec.get('dtype')!r}, not one of {sorted(_DTYPES)}: "
                "the header is damaged, save the dataset again",
            )
    if version >= 2:
        data_dir, checksums = header.get("data_dir"), header.get("checksums")
        if not _is_version(data_dir, version):
            raise _fail(header_file, f"names data_dir={data_dir!r}, not a version folder")
        if not isinstance(checksums, dict) or set(checksums) != set(arrays):
            raise _fail(header_file, "lacks a checksum for every array: save the dataset again")
    _verify_header(header_file, header)
    return header


def _verify_header(header_file: Path, header: dict[str, Any]) -> None:
    """Compare the header's own checksum (required from format 3; checked wherever present)."""
    checksum = header.get(HEADER_CHECKSUM)
    if checksum is None:
        if header["format_version"] >= FORMAT_VERSION:
            raise _fail(
                header_file,
                f"lacks its {HEADER_CHECKSUM!r}: the header is damaged; save or copy the "
                "dataset again",
            )
        return  # datasets from before header checksums load unverified
    got = header_digest(header)
    if checksum != got:
        raise _fail(
            header_file,
            f"fails its checksum ({str(checksum)[:24]}… != {got[:24]}… of its content): the "
            "header (env id, spaces, shapes, meta) was modified or damaged on disk; save or copy "
            "the dataset again",
        )


def _check_entries(path: Path, header: dict[str, Any]) -> Path:
    """The folder holding the arrays; refuse any entry there the header does not account for."""
    arrays = {f"{k}.memmap" for k in header["arrays"]}
    if header["format_version"] == 1:
        folder, allowed = path, arrays | {HEADER_NAME, _TD_META}
    else:
        folder, allowed = path / header["data_dir"], arrays
        for entry in path.iterdir():  # other versions and temporaries: concurrent or killed saves
            name = entry.name
            if name == HEADER_NAME or name.startswith((f".{HEADER_NAME}.tmp-", ".old-")):
                continue  # the header, or a save's work in progress
            if _is_version(name) or _LOCK_RE.fullmatch(name):  # never read unless named
                continue
            raise _fail(
                path,
                f"holds an unexpected entry {name!r}: a ccmbrl dataset holds only its header and "
                "version folders, and loading never runs other files; remove it",
            )
        if folder.is_symlink():
            raise _fail(folder, f"is a symbolic link: {_SYMLINK_FIX}")
    if not folder.is_dir():
        raise FileNotFoundError(folder)
    for entry in folder.iterdir():
        if entry.name in allowed and entry.is_symlink():
            raise _fail(entry, f"is a symbolic link: {_SYMLINK_FIX}")
        is_file = entry.is_file()
        if entry.name in allowed and not is_file and not entry.exists():
            raise FileNotFoundError(entry)  # removed by a concurrent save: the caller retries
        if entry.name not in allowed or not is_file:
            raise _fail(
                folder,
                f"holds an entry {entry.name!r} its header does not name: a dataset holds only "
                "the arrays of its header (loading never unpickles); remove it or save again",
            )
    return folder


def _open_array(folder: Path, name: str) -> tuple[int, int]:
    """Open ``folder/name`` read-only, refusing symbolic links (the folder's too) and anything
    but a regular file; return ``(fd, size)``. ``FileNotFoundError``: removed meanwhile."""
    file = folder / name
    dir_fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | _NOFOLLOW)
    try:
        fd = os.open(name, os.O_RDONLY | _NOFOLLOW, dir_fd=dir_fd)
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise _fail(file, f"is a symbolic link: {_SYMLINK_FIX}") from None
        raise
    finally:
        os.close(dir_fd)
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise _fail(file, f"is not a regular file: {_SYMLINK_FIX}")
    return fd, st.st_size


def _map_file(file: Path, fd: int, dtype: torch.dtype, shape: list[int]) -> MemoryMappedTensor:
    """A private (copy-on-write) read-only-file mapping of the open file ``fd`` (closed here):
    writes to the tensor never reach the file."""
    with os.fdopen(fd, "rb") as f:
        raw = np.memmap(f, dtype=np.uint8, mode="c")
    tensor = MemoryMappedTensor(torch.from_numpy(raw).view(dtype).reshape(shape))
    tensor.filename, tensor._handler, tensor.index = str(file), None, None
    tensor.parent_shape = torch.Size(shape)
    return tensor


def _array_digest(algo: str, tensor: torch.Tensor) -> str:
    return _HASHERS[algo](memoryview(tensor.reshape(-1).view(torch.uint8).numpy())).hexdigest()


def _map_arrays(path: Path, header: dict[str, Any], verify: bool) -> TensorDict:
    folder = _check_entries(path, header)
    n, tensors, checks = header["n"], {}, []
    for key, spec in header["arrays"].items():
        dtype = _DTYPES[spec["dtype"]]
        shape = spec["shape"]
        expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        file = folder / f"{key}.memmap"
        fd, size = _open_array(folder, file.name)  # FileNotFoundError: the caller retries
        if size != expected:
            os.close(fd)
            raise ValueError(
                f"{str(file)!r} holds {size} bytes, expected {expected} for shape "
                f"{shape} {spec['dtype']}: the dataset is truncated or damaged, save it again"
            )
        if expected == 0:
            os.close(fd)
            tensors[key] = torch.empty(shape, dtype=dtype)
            continue
        tensors[key] = _map_file(file, fd, dtype, shape)
        if verify and header["format_version"] >= 2:
            algo, _, want = str(header["checksums"][key]).partition(":")
            if algo not in _ARRAY_DIGESTS:
                raise _fail(file, f"has a {algo!r} checksum; this ccmbrl checks {_ARRAY_DIGESTS}")
            checks.append((key, file, algo, want))
    if checks:  # hashing releases the GIL: big arrays are checked in parallel
        total = sum(tensors[key].numel() * tensors[key].element_size() for key, *_ in checks)
        workers = min(len(checks), os.cpu_count() or 1) if total > _PARALLEL_BYTES else 1
        jobs = [(algo, tensors[key]) for key, _, algo, _ in checks]
        if workers > 1:
            with ThreadPoolExecutor(workers) as pool:
                digests = list(pool.map(lambda job: _array_digest(*job), jobs))
        else:
            digests = [_array_digest(*job) for job in jobs]
        for (_, file, algo, want), got in zip(checks, digests):
            if got != want:
                raise ValueError(
                    f"{str(file)!r} fails its checksum ({algo} {got[:16]}… != header's "
                    f"{want[:16]}…): the array was modified or damaged on disk; save or copy the "
                    "dataset again"
                )
    return TensorDict(tensors, batch_size=[n])
