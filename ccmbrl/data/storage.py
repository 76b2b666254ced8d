"""The on-disk format of a :class:`~ccmbrl.data.TransitionDataset`: writing, checking, mapping.

A saved dataset is a directory holding a JSON header (``ccmbrl_dataset.json``) and version
folders ``v-<pid>-<random>/`` of raw C-order ``<key>.memmap`` files, one per array. The header
names the current version folder and holds every array's shape, dtype and BLAKE2b checksum.
Saving writes a new version and then replaces the header atomically, so a reader sees the old or
the new dataset, never a half-written one; loading maps only the arrays the header names, as raw
bytes (nothing is unpickled), and refuses any other entry. Version-1 datasets (flat files next to
the header, no checksums) still load.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import re
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict

from ccmbrl._atomic import (
    DIGEST,
    STALE_AFTER_S,
    atomic_write_text,
    fsync_path,
    remove_path,
    remove_stale_leftovers,
    temp_name,
)

HEADER_NAME = "ccmbrl_dataset.json"
FORMAT = "ccmbrl.TransitionDataset"
FORMAT_VERSION = 2  # 2: arrays in a version folder, checksums; version 1 (flat) still loads
_FIELDS = ("obs", "action", "next_obs", "state", "next_state", "reward", "terminated")
_REQUIRED = ("obs", "action", "next_obs")
_WRITE_BYTES = 1 << 24  # bytes per write (and hash update) when saving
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

_VERSION_RE = re.compile(r"v-\d+-[0-9a-f]+")


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------
def write_arrays(td: TensorDict, folder: Path) -> dict[str, str]:
    """Write every field as a raw C-order ``<key>.memmap`` file; return their checksums."""
    folder.mkdir()
    checksums = {}
    for key, value in td.items():
        if not isinstance(value, torch.Tensor) or key not in _FIELDS:
            raise TypeError(
                f"field {key!r} ({type(value).__name__}) cannot be saved: a dataset holds "
                f"only the tensors {_FIELDS}"
            )
        file = folder / f"{key}.memmap"
        h = hashlib.new(DIGEST)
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
        checksums[key] = f"{DIGEST}:{h.hexdigest()}"
    fsync_path(folder)
    return checksums


def write_dataset(path: Path, header: dict[str, Any], td: TensorDict) -> Path:
    """Write ``td``'s arrays and ``header`` to the directory ``path`` (see
    :meth:`TransitionDataset.save <ccmbrl.data.TransitionDataset.save>` for the guarantees).

    :param path: target directory
    :param header: the dataset's header; ``data_dir`` and ``checksums`` are filled in here
    :param td: the arrays
    :return: the directory written
    """
    json.dumps(header)  # fails early on non-JSON meta
    if path.exists() and not (path / HEADER_NAME).is_file():
        raise ValueError(f"{str(path)!r} exists and is not a ccmbrl dataset: choose a new path")
    path.parent.mkdir(parents=True, exist_ok=True)
    name = glob.escape(path.name)
    remove_stale_leftovers(path.parent, [f".{name}.tmp-*", f".{name}.old-*"])
    version = f"v-{os.getpid()}-{uuid.uuid4().hex[:12]}"
    if not path.exists():
        tmp = path.parent / temp_name(path.name)
        try:
            tmp.mkdir()
            header["data_dir"], header["checksums"] = version, write_arrays(td, tmp / version)
            with open(tmp / HEADER_NAME, "w", encoding="utf-8") as f:
                f.write(json.dumps(header, indent=1))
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
                os.rename(tmp / version, path / version)  # replace theirs, as below
        finally:
            if tmp.exists():
                remove_path(tmp)
    else:
        current = _current_data_dir(path)
        # unreferenced versions: of killed writers, or orphaned by one killed mid-switch
        remove_stale_leftovers(
            path,
            ["v-*", ".old-*", f".{HEADER_NAME}.tmp-*"],
            keep=[current] if current else [],
            max_age=STALE_AFTER_S,
        )
        try:
            header["data_dir"] = version
            header["checksums"] = write_arrays(td, path / version)
        except BaseException:
            remove_path(path / version)
            raise
    # the switch: one atomic rename of the header
    old_header = _read_json(path / HEADER_NAME)
    try:
        atomic_write_text(path / HEADER_NAME, json.dumps(header, indent=1))
    except BaseException:
        remove_path(path / version)
        raise
    _remove_version(path, old_header, keep=version)
    return path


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
    return data_dir if isinstance(data_dir, str) and _VERSION_RE.fullmatch(data_dir) else None


def _remove_version(path: Path, old_header: Any, keep: str) -> None:
    """Remove the arrays a replaced header named (a version folder, or version 1's flat files)."""
    if not isinstance(old_header, dict):
        return
    data_dir = old_header.get("data_dir")
    if isinstance(data_dir, str) and _VERSION_RE.fullmatch(data_dir) and data_dir != keep:
        # renamed first, so a removal cut short leaves a leftover named after this process
        doomed = path / f".old-{os.getpid()}-{uuid.uuid4().hex[:12]}"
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


def _load_header(path: Path) -> dict[str, Any]:
    header_file = path / HEADER_NAME
    if not header_file.is_file():
        raise ValueError(
            f"{str(path)!r} is not a ccmbrl dataset (no {HEADER_NAME}): pass a directory "
            "written by TransitionDataset.save"
        )
    try:
        header = json.loads(header_file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{str(header_file)!r} is corrupt ({e}): save the dataset again") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise ValueError(f"{str(header_file)!r} is not a {FORMAT} header: wrong file")
    version = header.get("format_version")
    if version not in (1, FORMAT_VERSION):
        raise ValueError(
            f"{str(path)!r} has format_version={version!r}; this ccmbrl reads versions 1 and "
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
    if version == FORMAT_VERSION:
        data_dir, checksums = header.get("data_dir"), header.get("checksums")
        if not isinstance(data_dir, str) or not _VERSION_RE.fullmatch(data_dir):
            raise _fail(header_file, f"names data_dir={data_dir!r}, not a version folder")
        if not isinstance(checksums, dict) or set(checksums) != set(arrays):
            raise _fail(header_file, "lacks a checksum for every array: save the dataset again")
    return header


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
            if _VERSION_RE.fullmatch(name):  # never read unless the header names it
                continue
            raise _fail(
                path,
                f"holds an unexpected entry {name!r}: a ccmbrl dataset holds only its header and "
                "version folders, and loading never runs other files; remove it",
            )
    if not folder.is_dir():
        raise FileNotFoundError(folder)
    for entry in folder.iterdir():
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


def _map_file(file: Path, dtype: torch.dtype, shape: list[int]) -> MemoryMappedTensor:
    """A private (copy-on-write) read-only-file mapping: writes to the tensor never reach the
    file, and a file removed meanwhile raises ``FileNotFoundError`` (never re-creates it, as a
    read-write mapping would)."""
    raw = np.memmap(file, dtype=np.uint8, mode="c")
    tensor = MemoryMappedTensor(torch.from_numpy(raw).view(dtype).reshape(shape))
    tensor.filename, tensor._handler, tensor.index = str(file), None, None
    tensor.parent_shape = torch.Size(shape)
    return tensor


def _map_arrays(path: Path, header: dict[str, Any], verify: bool) -> TensorDict:
    folder = _check_entries(path, header)
    n, tensors = header["n"], {}
    for key, spec in header["arrays"].items():
        dtype = _DTYPES[spec["dtype"]]
        shape = spec["shape"]
        expected = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
        file = folder / f"{key}.memmap"
        size = file.stat().st_size  # FileNotFoundError: the caller retries (concurrent save)
        if size != expected:
            raise ValueError(
                f"{str(file)!r} holds {size} bytes, expected {expected} for shape "
                f"{shape} {spec['dtype']}: the dataset is truncated or damaged, save it again"
            )
        if expected == 0:
            tensors[key] = torch.empty(shape, dtype=dtype)
            continue
        tensor = _map_file(file, dtype, shape)  # FileNotFoundError: the caller retries
        if verify and header["format_version"] == FORMAT_VERSION:
            algo, _, want = str(header["checksums"][key]).partition(":")
            if algo != DIGEST:
                raise _fail(file, f"has a {algo!r} checksum; this ccmbrl checks {DIGEST!r} ones")
            raw = tensor.reshape(-1).view(torch.uint8).numpy()
            got = hashlib.new(DIGEST, memoryview(raw)).hexdigest()
            if got != want:
                raise ValueError(
                    f"{str(file)!r} fails its checksum ({DIGEST} {got[:16]}… != header's "
                    f"{want[:16]}…): the array was modified or damaged on disk; save or copy the "
                    "dataset again"
                )
        tensors[key] = tensor
    return TensorDict(tensors, batch_size=[n])
