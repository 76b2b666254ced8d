"""Transition datasets from pixel envs: ``collect()`` and the memory-mapped ``TransitionDataset``.

A dataset holds triples ``(obs, action, next_obs)`` of stacked frames plus the true ``state`` /
``next_state``, ``reward`` and ``terminated``. It is backed by a :class:`tensordict.TensorDict`;
``save`` writes tensordict's memory-mapped format plus a JSON header, and ``load`` maps it back
without reading it into RAM.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

import ccmbrl
from ccmbrl.envs import PixelObservation, find_pixel_wrapper, get_state_sampler
from ccmbrl.envs.dynamics import step_states

HEADER_NAME = "ccmbrl_dataset.json"
FORMAT = "ccmbrl.TransitionDataset"
FORMAT_VERSION = 1
_FIELDS = ("obs", "action", "next_obs", "state", "next_state", "reward", "terminated")
_REQUIRED = ("obs", "action", "next_obs")
_CHUNK = 2048  # transitions per collection chunk (progress-bar granularity)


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

    def save(self, path: str | os.PathLike) -> Path:
        """Write the dataset to the directory ``path`` atomically (temp dir, then rename).

        An existing dataset directory at ``path`` is replaced; anything else there is refused.

        :param path: target directory
        :return: the directory written
        """
        path = Path(path)
        header = json.dumps(self._header(), indent=1)  # fails early on non-JSON meta
        if path.exists() and not (path / HEADER_NAME).is_file():
            raise ValueError(f"{str(path)!r} exists and is not a ccmbrl dataset: choose a new path")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
        try:
            self._td.memmap(prefix=tmp, copy_existing=True)
            (tmp / HEADER_NAME).write_text(header)
            if path.exists():
                old = path.parent / f".{path.name}.old-{uuid.uuid4().hex[:8]}"
                os.replace(path, old)
                os.replace(tmp, path)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(tmp, path)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> TransitionDataset:
        """Map a saved dataset back from disk (it stays memory-mapped, not read into RAM).

        :param path: a directory written by :meth:`save`
        :return: the dataset
        """
        path = Path(path)
        header_file = path / HEADER_NAME
        if not header_file.is_file():
            raise ValueError(
                f"{str(path)!r} is not a ccmbrl dataset (no {HEADER_NAME}): pass a directory "
                "written by TransitionDataset.save"
            )
        try:
            header = json.loads(header_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{str(header_file)!r} is corrupt ({e}): save the dataset again"
            ) from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise ValueError(f"{str(header_file)!r} is not a {FORMAT} header: wrong file")
        if header.get("format_version") != FORMAT_VERSION:
            raise ValueError(
                f"{str(path)!r} has format_version={header.get('format_version')!r}; this ccmbrl "
                f"reads version {FORMAT_VERSION}: re-collect or convert the dataset"
            )
        n, arrays = header.get("n"), header.get("arrays", {})
        if not isinstance(n, int) or any(k not in arrays for k in _REQUIRED):
            raise ValueError(f"{str(header_file)!r} lacks n or the obs/action/next_obs arrays")
        for key, spec in arrays.items():
            if key not in _FIELDS or not spec.get("shape") or spec["shape"][0] != n:
                raise ValueError(f"{str(header_file)!r}: array {key!r} {spec!r} does not fit n={n}")
            expected = (
                math.prod(spec["shape"])
                * torch.empty((), dtype=getattr(torch, spec["dtype"])).element_size()
            )
            file = path / f"{key}.memmap"
            size = file.stat().st_size if file.is_file() else None
            if size != expected:
                raise ValueError(
                    f"{str(file)!r} holds {size} bytes, expected {expected} for shape "
                    f"{spec['shape']} {spec['dtype']}: the dataset is truncated or damaged, "
                    "save it again"
                )
        try:
            td = TensorDict.load_memmap(path)
        except Exception as e:  # tensordict's own metadata is damaged
            raise ValueError(
                f"cannot map {str(path)!r} ({e}): the dataset is damaged, save it again"
            ) from None
        for key, spec in arrays.items():
            got = td.get(key, None)
            if (
                got is None
                or list(got.shape) != spec["shape"]
                or str(got.dtype) != f"torch.{spec['dtype']}"
            ):
                raise ValueError(f"{str(path)!r}: array {key!r} does not match its header {spec!r}")
        return cls(
            td,
            observation_space=space_from_json(header["observation_space"]),
            action_space=space_from_json(header["action_space"]),
            env_id=header.get("env_id"),
            meta=header.get("meta") or {},
        )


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
    }
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
    return TransitionDataset.from_tensors(
        **tensors,
        observation_space=pixel.observation_space,
        action_space=env.action_space,
        env_id=env_id,
        meta=meta,
    )
