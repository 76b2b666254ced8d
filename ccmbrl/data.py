"""Transition datasets from pixel envs: ``collect()`` and the memory-mapped ``TransitionDataset``.

A dataset holds triples ``(obs, action, next_obs)`` of stacked frames plus the true ``state`` /
``next_state``, ``reward`` and ``terminated``. It is backed by a :class:`tensordict.TensorDict`;
``save`` writes one raw memory-mappable file per array plus a JSON header with their checksums,
and ``load`` maps them back without reading them into RAM (and without unpickling anything).
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import re
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import MemoryMappedTensor, TensorDict
from tqdm.auto import tqdm

import ccmbrl
from ccmbrl._atomic import (
    DIGEST,
    STALE_AFTER_S,
    atomic_write_text,
    fsync_path,
    remove_path,
    remove_stale_leftovers,
    temp_name,
)
from ccmbrl.envs import PixelObservation, find_pixel_wrapper, get_state_sampler
from ccmbrl.envs.dynamics import step_states

HEADER_NAME = "ccmbrl_dataset.json"
FORMAT = "ccmbrl.TransitionDataset"
FORMAT_VERSION = 2  # 2: arrays in a version folder, checksums; version 1 (flat) still loads
_FIELDS = ("obs", "action", "next_obs", "state", "next_state", "reward", "terminated")
_REQUIRED = ("obs", "action", "next_obs")
_CHUNK = 2048  # transitions per collection chunk (progress-bar granularity)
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


# --------------------------------------------------------------------------------------------
# Spaces <-> JSON (no pickling)
# --------------------------------------------------------------------------------------------
def _num(x: float) -> float | str:
    return float(x) if math.isfinite(x) else str(float(x))  # "inf", "-inf", "nan" as strings


def _array_json(a: np.ndarray) -> Any:
    flat = a.reshape(-1)
    if flat.size and np.all(flat == flat[0]):
        return _num(flat[0].item())  # a constant bound is stored once
    return [_num(v) for v in flat.tolist()]


def space_to_json(space: gym.Space) -> dict[str, Any]:
    """A JSON-able description of a Box, Discrete, MultiDiscrete, MultiBinary, Tuple or Dict space.

    :param space: the gymnasium space
    :return: a dict of plain values (``space_from_json`` rebuilds the space)
    """
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": np.dtype(space.dtype).name,
            "low": _array_json(space.low),
            "high": _array_json(space.high),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist()}
    if isinstance(space, gym.spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_json(s) for s in space.spaces]}
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(s) for k, s in space.spaces.items()}}
    raise TypeError(
        f"cannot serialise space {space!r}: use Box, Discrete, MultiDiscrete, MultiBinary, "
        "Tuple or Dict spaces"
    )


def space_from_json(data: dict[str, Any]) -> gym.Space:
    """Rebuild a space written by :func:`space_to_json`.

    :param data: the JSON description
    :return: the gymnasium space
    """
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "Box":
        shape, dtype = tuple(data["shape"]), np.dtype(data["dtype"])

        def bound(v: Any) -> np.ndarray:
            vals = np.asarray(v if isinstance(v, list) else [v], dtype=object)
            arr = np.array([float(x) for x in vals.reshape(-1)], dtype=np.float64)
            return np.broadcast_to(arr, shape) if arr.size == 1 else arr.reshape(shape)

        return gym.spaces.Box(
            bound(data["low"]).astype(dtype),
            bound(data["high"]).astype(dtype),
            shape=shape,
            dtype=dtype,
        )
    if kind == "Discrete":
        return gym.spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
    if kind == "MultiDiscrete":
        return gym.spaces.MultiDiscrete(data["nvec"])
    if kind == "MultiBinary":
        return gym.spaces.MultiBinary(data["n"])
    if kind == "Tuple":
        return gym.spaces.Tuple([space_from_json(s) for s in data["spaces"]])
    if kind == "Dict":
        return gym.spaces.Dict({k: space_from_json(s) for k, s in data["spaces"].items()})
    raise ValueError(f"unknown space description {data!r}: expected one written by space_to_json")


# --------------------------------------------------------------------------------------------
# The dataset
# --------------------------------------------------------------------------------------------
class TransitionDataset:
    """Transitions ``(obs, action, next_obs)`` with true states, backed by a TensorDict.

    Fields (torch tensors, first dimension N): ``obs`` and ``next_obs`` uint8 ``(N, F, H, W)``;
    ``action`` the raw env actions (float32 ``(N, *shape)`` for Box, int64 ``(N,)`` for
    Discrete); ``state``, ``next_state`` float64 ``(N, d)``; ``reward`` float32 ``(N,)``;
    ``terminated`` bool ``(N,)``. Optional fields are ``None`` when absent.

    :param td: the backing TensorDict with ``batch_size=[N]``
    :param observation_space: the pixel env's observation space
    :param action_space: the env's action space
    :param env_id: the Gymnasium id the data came from, if known
    :param meta: free-form JSON-able metadata (sampler, seed, ...)
    """

    def __init__(
        self,
        td: TensorDict,
        *,
        observation_space: gym.Space,
        action_space: gym.Space,
        env_id: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(td, TensorDict) or len(td.batch_size) != 1:
            raise TypeError(f"td={td!r} must be a TensorDict with a 1-D batch_size [N]")
        missing = [k for k in _REQUIRED if k not in td]
        if missing:
            raise ValueError(f"the TensorDict lacks {missing}: give obs, action and next_obs")
        self._td = td
        self.observation_space = observation_space
        self.action_space = action_space
        self.env_id = env_id
        self.meta = dict(meta or {})

    @classmethod
    def from_tensors(
        cls,
        *,
        obs: torch.Tensor,
        action: torch.Tensor,
        next_obs: torch.Tensor,
        observation_space: gym.Space,
        action_space: gym.Space,
        state: torch.Tensor | None = None,
        next_state: torch.Tensor | None = None,
        reward: torch.Tensor | None = None,
        terminated: torch.Tensor | None = None,
        env_id: str | None = None,
        meta: dict[str, Any] | None = None,
    ) -> TransitionDataset:
        """Wrap tensors (or numpy arrays, or memory-mapped tensors) without copying them.

        :param obs: uint8 ``(N, F, H, W)``
        :param action: raw env actions, first dimension N
        :param next_obs: uint8 ``(N, F, H, W)``
        :param observation_space: the pixel env's observation space
        :param action_space: the env's action space
        :param state: true states ``(N, d)`` (optional)
        :param next_state: true next states ``(N, d)`` (optional)
        :param reward: rewards ``(N,)`` (optional)
        :param terminated: termination flags ``(N,)`` (optional)
        :param env_id: the Gymnasium id, if known
        :param meta: free-form JSON-able metadata
        :return: the dataset
        """
        given = dict(
            obs=obs,
            action=action,
            next_obs=next_obs,
            state=state,
            next_state=next_state,
            reward=reward,
            terminated=terminated,
        )
        tensors = {k: torch.as_tensor(v) for k, v in given.items() if v is not None}
        n = {k: v.shape[0] if v.dim() else None for k, v in tensors.items()}
        if len(set(n.values())) != 1 or None in n.values():
            raise ValueError(f"every field needs the same first dimension N, got {n}")
        td = TensorDict(tensors, batch_size=[next(iter(n.values()))])
        return cls(
            td,
            observation_space=observation_space,
            action_space=action_space,
            env_id=env_id,
            meta=meta,
        )

    # -- fields ------------------------------------------------------------------------------
    @property
    def td(self) -> TensorDict:
        """The backing TensorDict (memory-mapped after :meth:`load`)."""
        return self._td

    def _get(self, key: str) -> torch.Tensor | None:
        return self._td.get(key, None)

    obs = property(lambda self: self._get("obs"), doc="uint8 (N, F, H, W) observations")
    action = property(lambda self: self._get("action"), doc="raw env actions, first dim N")
    next_obs = property(lambda self: self._get("next_obs"), doc="uint8 (N, F, H, W) next obs")
    state = property(lambda self: self._get("state"), doc="float64 (N, d) true states")
    next_state = property(lambda self: self._get("next_state"), doc="float64 (N, d) next states")
    reward = property(lambda self: self._get("reward"), doc="float32 (N,) rewards")
    terminated = property(lambda self: self._get("terminated"), doc="bool (N,) terminations")

    def __len__(self) -> int:
        return int(self._td.batch_size[0])

    def __getitem__(self, index: Any) -> TransitionDataset | TensorDict:
        """``ds[i:j]`` / ``ds[index_tensor]`` → a dataset; ``ds[i]`` → one row as a TensorDict."""
        if isinstance(index, (int, np.integer)):
            return self._td[int(index)]
        return TransitionDataset(
            self._td[index],
            observation_space=self.observation_space,
            action_space=self.action_space,
            env_id=self.env_id,
            meta=self.meta,
        )

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={tuple(v.shape)}" for k, v in self._td.items())
        return f"TransitionDataset(n={len(self)}, env_id={self.env_id!r}, {fields})"

    # -- persistence -------------------------------------------------------------------------
    def _header(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "ccmbrl_version": ccmbrl.__version__,
            "env_id": self.env_id,
            "n": len(self),
            "observation_space": space_to_json(self.observation_space),
            "action_space": space_to_json(self.action_space),
            "sampler": self.meta.get("sampler"),
            "seed": self.meta.get("seed"),
            "meta": self.meta,
            "arrays": {
                k: {"shape": list(v.shape), "dtype": str(v.dtype).removeprefix("torch.")}
                for k, v in self._td.items()
            },
        }

    def _write_arrays(self, folder: Path) -> dict[str, str]:
        """Write every field as a raw C-order ``<key>.memmap`` file; return their checksums."""
        folder.mkdir()
        checksums = {}
        for key, value in self._td.items():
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

    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to the directory ``path``; a reader never sees it missing or half-done.

        The arrays go to a new version folder ``path/v-<pid>-<random>/`` (one raw
        ``<key>.memmap`` file each, flushed to disk), then the JSON header
        ``path/ccmbrl_dataset.json`` — which names that folder and holds a BLAKE2b checksum of
        every array — is replaced atomically, and only then is the previous version removed. So
        a concurrent :meth:`load` gets the old or the new dataset, and a killed ``save`` leaves
        the previous one intact; leftovers of killed writers are removed by the next ``save``.
        A new ``path`` is built under a temporary name and renamed into place. An existing
        dataset at ``path`` is replaced; anything else there is refused.

        :param path: target directory
        :return: the directory written
        """
        path = Path(path)
        header = self._header()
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
                header["data_dir"], header["checksums"] = version, self._write_arrays(tmp / version)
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
                header["checksums"] = self._write_arrays(path / version)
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

    @classmethod
    def load(cls, path: str | os.PathLike, *, verify: bool = True) -> TransitionDataset:
        """Map a saved dataset back from disk (it stays memory-mapped, not read into RAM).

        Nothing is unpickled: only the arrays the JSON header names are mapped, as raw bytes of
        the header's dtype and shape; any other entry in the folder (a pickle, an extra file) is
        refused, as is a dtype, shape or name the header may not give. With ``verify`` every
        array's BLAKE2b checksum is compared to the header's (a flipped byte is caught).

        :param path: a directory written by :meth:`save`
        :param verify: check the arrays' checksums (reads each file once: about 0.2 s per 100 MB
            on 2 cores)
        :return: the dataset
        """
        path = Path(path)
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
        try:
            observation_space = space_from_json(header["observation_space"])
            action_space = space_from_json(header["action_space"])
        except (KeyError, TypeError, ValueError) as e:
            raise _fail(path / HEADER_NAME, f"has a damaged space ({e!r}): save it again") from None
        env_id, meta = header.get("env_id"), header.get("meta") or {}
        if not (env_id is None or isinstance(env_id, str)) or not isinstance(meta, dict):
            raise _fail(path / HEADER_NAME, "has a damaged env_id or meta: save it again")
        return cls(
            td,
            observation_space=observation_space,
            action_space=action_space,
            env_id=env_id,
            meta=meta,
        )


# --------------------------------------------------------------------------------------------
# Persistence helpers (no pickling anywhere)
# --------------------------------------------------------------------------------------------
_VERSION_RE = re.compile(r"v-\d+-[0-9a-f]+")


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


# --------------------------------------------------------------------------------------------
# Collection
# --------------------------------------------------------------------------------------------
def _sample_actions(
    space: gym.Space, rng: np.random.Generator, shape: tuple[int, ...]
) -> np.ndarray:
    if isinstance(space, gym.spaces.Discrete):
        return rng.integers(space.start, space.start + space.n, size=shape, dtype=np.int64)
    if isinstance(space, gym.spaces.Box):
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(
                f"action space {space!r} is unbounded: uniform actions need finite bounds"
            )
        a = rng.uniform(space.low, space.high, size=(*shape, *space.shape))
        return a.astype(np.float32)
    raise TypeError(f"action space {space!r} is not supported: use a Box or Discrete action space")


def _policy_fn(
    policy: Any, space: gym.Space, rng: np.random.Generator
) -> Callable[[np.ndarray], Any]:
    if policy is None:

        def random_action(obs: np.ndarray) -> Any:
            action = _sample_actions(space, rng, (1,))[0]
            return int(action) if isinstance(space, gym.spaces.Discrete) else action

        return random_action
    if hasattr(policy, "predict"):  # an SB3 model or policy
        return lambda obs: policy.predict(obs, deterministic=False)[0]
    if callable(policy):
        return policy
    raise TypeError(f"policy={policy!r} must be None, a callable obs -> action, or have .predict()")


def _as_env(
    env: str | gym.Env, env_kwargs: dict[str, Any] | None
) -> tuple[gym.Env, str | None, bool]:
    if isinstance(env, str):
        made = gym.make(env, **(env_kwargs or {}))
        return made, env, True
    if isinstance(env, gym.Env):
        if env_kwargs:
            raise ValueError(
                "env_kwargs are only used with an env id: configure the instance instead"
            )
        return env, env.spec.id if env.spec is not None else None, False
    raise TypeError(f"env={env!r} must be a Gymnasium id or a gymnasium.Env (a pixel env)")


def _collect_uniform(
    env: gym.Env,
    pixel: PixelObservation,
    n: int,
    rng: np.random.Generator,
    seed: int | None,
    bar: tqdm,
) -> dict[str, np.ndarray]:
    if pixel.base_env_id is None:
        raise ValueError(
            "sampler='uniform' needs the base env id: create the base env with gym.make(id)"
        )
    draw = get_state_sampler(pixel.base_env_id)
    base, space, f = env.unwrapped, env.action_space, pixel.frames
    env.reset(seed=seed)  # seeds the base env's own generator (noise, if any)
    first = np.asarray(draw(rng, n), dtype=np.float64)
    d = first.shape[1]
    # s0 from the box, then f - 1 random actions build the history and one more the transition
    actions = _sample_actions(space, rng, (n, f))
    states = np.empty((n, f + 1, d))
    states[:, 0] = first
    reward, terminated = np.empty(n, np.float32), np.empty(n, bool)
    obs = np.empty((n, f, *pixel.size), np.uint8)
    next_obs = np.empty_like(obs)
    for lo in range(0, n, _CHUNK):
        hi = min(n, lo + _CHUNK)
        for k in range(f):  # the base env's own dynamics from each state (see envs.dynamics)
            nxt, r, term = step_states(base, states[lo:hi, k], actions[lo:hi, k])
            states[lo:hi, k + 1] = nxt
        reward[lo:hi], terminated[lo:hi] = r, term
        # Draw straight into the dataset: the history frames, then only the new next frame.
        flat_obs = obs[lo:hi].reshape((hi - lo) * f, *pixel.size)
        pixel.render_frames(states[lo:hi, :f].reshape(-1, d), out=flat_obs)
        pixel.render_frames(states[lo:hi, f], out=next_obs[lo:hi, -1])
        next_obs[lo:hi, :-1] = obs[lo:hi, 1:]
        bar.update(hi - lo)
    return dict(
        obs=obs,
        action=actions[:, -1],
        next_obs=next_obs,
        state=states[:, -2],
        next_state=states[:, -1],
        reward=reward,
        terminated=terminated,
    )


def _collect_rollout(
    env: gym.Env, pixel: PixelObservation, n: int, act: Callable, seed: int | None, bar: tqdm
) -> dict[str, np.ndarray]:
    obs_buf = np.empty((n, pixel.frames, *pixel.size), np.uint8)
    next_buf = np.empty_like(obs_buf)
    actions, states, next_states = [], [], []
    reward, terminated = np.empty(n, np.float32), np.empty(n, bool)
    obs, info = env.reset(seed=seed)
    for i in range(n):
        action = act(obs)
        next_obs, r, term, trunc, next_info = env.step(action)
        obs_buf[i], next_buf[i], reward[i], terminated[i] = obs, next_obs, r, term
        actions.append(np.asarray(action))
        states.append(info["state"])
        next_states.append(next_info["state"])
        if term or trunc:  # a new episode: never a transition across the boundary
            obs, info = env.reset()
        else:
            obs, info = next_obs, next_info
        bar.update(1)
    action_arr = np.stack(actions)
    if isinstance(env.action_space, gym.spaces.Discrete):
        action_arr = action_arr.astype(np.int64).reshape(n)
    else:
        action_arr = action_arr.astype(np.float32).reshape(n, *env.action_space.shape)
    return dict(
        obs=obs_buf,
        action=action_arr,
        next_obs=next_buf,
        state=np.stack(states),
        next_state=np.stack(next_states),
        reward=reward,
        terminated=terminated,
    )


def _env_dt(env: gym.Env) -> float | None:
    """The env's time step from its task (``None`` for envs without one)."""
    from ccmbrl.tasks import TASKS

    task = TASKS.get(find_pixel_wrapper(env).base_env_id or "")
    return None if task is None else task.env_dt(env)


def collect(
    env: str | gym.Env,
    n: int,
    *,
    sampler: str = "uniform",
    policy: Any = None,
    seed: int | None = None,
    progress_bar: bool = False,
    env_kwargs: dict[str, Any] | None = None,
) -> TransitionDataset:
    """Collect ``n`` transitions from a pixel env.

    ``"uniform"``: the first history state s0 is drawn from the env's state box
    (:func:`ccmbrl.envs.get_state_sampler`), ``frames - 1`` uniform random actions step it to the
    current state (so the previous frame is one random action before it, the PCC convention:
    ``obs = [img s0, img s1]``, ``next_obs = [img s1, img s2]``), and a uniform action steps the
    base env's own dynamics (its unwrapped ``state`` is set, then ``step``) to the next state.
    ``"rollout"``: episodes from resets under ``policy`` (default: uniform random actions),
    never a transition across an episode boundary.

    :param env: a pixel env id (e.g. ``"ccmbrl/PixelPendulum-v1"``) or pixel env instance
    :param n: number of transitions
    :param sampler: ``"uniform"`` or ``"rollout"``
    :param policy: for ``"rollout"``: ``None`` (random), a callable ``obs -> action``, or an
        object with SB3's ``predict(obs, deterministic)``
    :param seed: seed of every random source (same seed, same dataset)
    :param progress_bar: show a tqdm progress bar
    :param env_kwargs: ``gym.make`` keyword arguments when ``env`` is an id (``{"dt": 0.1}``)
    :return: the dataset
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"n={n!r} must be a positive integer number of transitions, e.g. n=15000")
    if sampler not in ("uniform", "rollout"):
        raise ValueError(f"sampler={sampler!r} is unknown: use sampler='uniform' or 'rollout'")
    if sampler == "uniform" and policy is not None:
        raise ValueError(
            "policy is only used with sampler='rollout': drop policy= or change sampler"
        )
    env, env_id, owned = _as_env(env, env_kwargs)
    try:
        pixel = find_pixel_wrapper(env)
        rng = np.random.default_rng(seed)
        with tqdm(total=int(n), desc=f"collect {sampler}", disable=not progress_bar) as bar:
            if sampler == "uniform":
                arrays = _collect_uniform(env, pixel, int(n), rng, seed, bar)
            else:
                env.action_space.seed(seed)
                act = _policy_fn(policy, env.action_space, rng)
                arrays = _collect_rollout(env, pixel, int(n), act, seed, bar)
    finally:
        if owned:
            env.close()
    meta = {
        "sampler": sampler,
        "seed": seed,
        "base_env_id": pixel.base_env_id,
        "frames": pixel.frames,
        "size": list(pixel.size),
        "env_kwargs": env_kwargs or {},
        "dt": _env_dt(env),
    }
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
    return TransitionDataset.from_tensors(
        **tensors,
        observation_space=pixel.observation_space,
        action_space=env.action_space,
        env_id=env_id,
        meta=meta,
    )
