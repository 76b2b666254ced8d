"""The in-memory :class:`TransitionDataset`: transitions as torch tensors in a TensorDict.

Saving and loading are methods here; the on-disk format they use is :mod:`ccmbrl.data.storage`.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict

import ccmbrl
from ccmbrl.data.spaces import space_from_json, space_to_json
from ccmbrl.data.storage import (
    _REQUIRED,
    FORMAT,
    FORMAT_VERSION,
    HEADER_NAME,
    _fail,
    read_dataset,
    write_dataset,
)


def _positive(value: Any, name: str, example: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}={value!r} must be a whole number >= 1, e.g. {example}")
    return int(value)


class TransitionDataset:
    """Transitions ``(obs, action, next_obs)`` with true states, backed by a TensorDict.

    Fields (torch tensors, first dimension N): ``obs`` and ``next_obs`` uint8 ``(N, F, H, W)``;
    ``action`` the raw env actions (float32 ``(N, *shape)`` for Box, int64 ``(N,)`` for
    Discrete); ``state``, ``next_state`` float64 ``(N, d)``; ``reward`` float32 ``(N,)``;
    ``terminated`` bool ``(N,)``; ``prev_action`` float32 ``(N, m)``, the *model-space* action
    (:func:`ccmbrl.models.to_model_action`) taken just before the last frame of ``obs``, zeros
    where none was (an episode's first step), NaN where it is unknown (transitions an agent's
    replay buffer copied from a dataset without it): what a world model whose latent carries the
    previous action reads (``FrameAE(previous_action=True)``). Optional fields are ``None`` when
    absent.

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
        prev_action: torch.Tensor | None = None,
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
        :param prev_action: model-space actions ``(N, m)`` taken before each ``obs``'s last
            frame, zeros at an episode's first step (optional)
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
            prev_action=prev_action,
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
    prev_action = property(
        lambda self: self._get("prev_action"),
        doc="float32 (N, m) model-space actions before each obs's last frame (zeros: none)",
    )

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

    # -- sequences ---------------------------------------------------------------------------
    def continuity(self, *, stride: int = 1, chunk: int = 4096) -> torch.Tensor:
        """Whether each transition continues into the one ``stride`` rows later, bool ``(N,)``.

        Row ``t`` continues when ``next_obs[t] == obs[t + stride]`` (every pixel; the data keeps
        no episode boundaries, and this equality is exact: inside an episode the next
        transition starts from the very observation this one ended in) and ``terminated[t]`` is
        false. It breaks at every reset of a trajectory (termination, time-limit truncation),
        at the replay buffer's wrap-around, and between any two uniformly sampled transitions.
        The last ``stride`` rows never continue.

        :param stride: rows between consecutive steps of one trajectory: 1, or the number of
            envs of a VecEnv whose steps were stored interleaved
        :param chunk: rows compared at a time (bounds the memory used)
        :return: bool ``(N,)``
        """
        stride = _positive(stride, "stride", "stride=1")
        n = len(self)
        out = torch.zeros(n, dtype=torch.bool)
        obs, next_obs = self.obs, self.next_obs
        for lo in range(0, max(n - stride, 0), int(chunk)):
            hi = min(n - stride, lo + int(chunk))
            ended = torch.as_tensor(next_obs[lo:hi])
            same = ended == torch.as_tensor(obs[lo + stride : hi + stride])
            out[lo:hi] = same.reshape(hi - lo, -1).all(1)
        if self.terminated is not None:
            out &= ~torch.as_tensor(self.terminated).reshape(n).bool()
        return out

    def sequences(self, length: int, *, stride: int = 1) -> torch.Tensor:
        """Index windows of ``length`` consecutive transitions of one trajectory, ``(W, length)``.

        Window ``w`` holds the rows ``s, s + stride, …, s + (length - 1) * stride`` of one
        start ``s``, where each row continues into the next (:meth:`continuity`): so
        ``next_obs[idx[:, k]] == obs[idx[:, k + 1]]``. Every such start is returned (windows
        overlap), in row order; ``dataset.td[idx]`` is a TensorDict of batch size ``(W, length)``.

        Data collected along trajectories has windows: ``collect(env, n, sampler="rollout")``
        and an agent's replay buffer (``MPCAgent.buffer_dataset()``; with ``n_envs`` envs pass
        ``stride=n_envs``). ``collect``'s default ``sampler="uniform"`` draws every transition
        from its own random state and has none: it is refused.

        :param length: transitions per window (>= 1)
        :param stride: rows between consecutive steps (see :meth:`continuity`)
        :return: int64 row indices ``(W, length)``
        :raises ValueError: uniformly sampled data, or no window of that length
        """
        length = _positive(length, "length", "length=16")
        stride = _positive(stride, "stride", "stride=1")
        sampler = self.meta.get("sampler")
        if sampler == "uniform":
            raise ValueError(
                f"this dataset was collected with sampler={sampler!r}: each transition starts "
                "from its own random state, so it has no sequences of consecutive transitions; "
                "collect it with collect(env, n, sampler='rollout') or use an agent's replay "
                "buffer (MPCAgent.buffer_dataset())"
            )
        n = len(self)
        span = (length - 1) * stride
        starts = torch.arange(max(n - span, 0))
        ok = torch.ones(len(starts), dtype=torch.bool)
        if length > 1 and len(starts):
            cont = self.continuity(stride=stride)
            for k in range(length - 1):
                ok &= cont[starts + k * stride]
        starts = starts[ok]
        if len(starts) == 0:
            raise ValueError(
                f"the dataset ({n} transitions, sampler={sampler!r}) has no window of "
                f"length={length} consecutive transitions (next_obs[t] == obs[t + {stride}]): "
                "collect trajectories (collect(env, n, sampler='rollout'), or an agent's replay "
                "buffer; stride=n_envs for a VecEnv's), or ask for a shorter length"
            )
        return starts[:, None] + stride * torch.arange(length)[None, :]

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
        """Write the dataset to the directory ``path``; a reader never sees it missing or half-done.

        The arrays go to a new version folder ``path/v-<random>/`` (one raw ``<key>.memmap``
        file each, flushed to disk), then the JSON header ``path/ccmbrl_dataset.json`` — which
        names that folder, holds a SHA-256 checksum of every array and a BLAKE2b checksum of its
        own content — is replaced atomically, and only then is the previous version removed. So
        a concurrent :meth:`load` gets the old or the new dataset, and a killed ``save`` leaves
        the previous one intact. Work in progress is owned through a ``flock`` held by the
        writer (never judged by its process id), so concurrent writers — also in other
        containers sharing the folder — never remove each other's work, and leftovers of killed
        writers are removed by the next ``save``. A new ``path`` is built under a temporary name
        and renamed into place. An existing dataset at ``path`` is replaced; anything else there
        is refused, as is a ``path`` inside another saved dataset's folder.

        :param path: target directory
        :return: the directory written
        """
        return write_dataset(Path(path), self._header(), self._td)

    @classmethod
    def load(cls, path: str | os.PathLike, *, verify: bool = True) -> TransitionDataset:
        """Map a saved dataset back from disk (it stays memory-mapped, not read into RAM).

        Nothing is unpickled: only the arrays the JSON header names are mapped, as raw bytes of
        the header's dtype and shape; any other entry in the folder (a pickle, an extra file) is
        refused, as is a dtype, shape or name the header may not give, and a symbolic link for
        the header, the version folder or an array. The header's own checksum is always
        verified (a flipped bit in the env id, a space bound or ``meta`` is caught; headers
        from before format 3 have none and load unverified). With ``verify`` every array's
        checksum is compared to the header's too (a flipped byte is caught).

        :param path: a directory written by :meth:`save`
        :param verify: check the arrays' checksums (reads each file once, big arrays in
            parallel threads: 0.03 to 0.06 s per 100 MB on 2 cores)
        :return: the dataset
        """
        path = Path(path)
        td, header = read_dataset(path, verify=verify)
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
