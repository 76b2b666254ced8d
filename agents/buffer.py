"""The agent's replay buffer: torchrl's TensorDictReplayBuffer on memory-mapped storage.

Transitions are stored in the ``TransitionDataset`` layout (uint8 observations, raw env actions),
so the buffer's content is handed to ``ccmbrl.training.fit`` as a dataset of memmap views.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from ccmbrl._atomic import OwnerLock, remove_stale_leftovers
from ccmbrl.data import TransitionDataset
from ccmbrl.models import space_action_dim
from ccmbrl.training import check_dataset_env

__all__ = [
    "add_dataset",
    "as_dataset",
    "buffer_folder",
    "check_buffer_dataset",
    "make_replay_buffer",
    "remove_buffer_folder",
    "setup_buffer",
    "step_transitions",
    "transitions",
]


class _QuietStorageInit(logging.Filter):
    """Drops torchrl's ``Initialized LazyMemmapStorage ...`` INFO record.

    torchrl logs it (to stdout, with raw ANSI colour codes) on every buffer's first write, so
    every ``MPCAgent`` printed it even at ``verbose=0``. Only that record is dropped; torchrl's
    other messages, and this one when the user sets ``RL_LOGGING_LEVEL``, still show.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Initialized LazyMemmapStorage")


def _quiet_torchrl_storage_log() -> None:
    if "RL_LOGGING_LEVEL" in os.environ:  # the user asked for torchrl's logs
        return
    log = logging.getLogger("torchrl")
    if not any(isinstance(f, _QuietStorageInit) for f in log.filters):
        log.addFilter(_QuietStorageInit())


_quiet_torchrl_storage_log()


#: Name prefix of the replay buffers' memmap folders (a random suffix follows).
BUFFER_PREFIX = "ccmbrl_mpc_buffer_"

#: This process's buffer folders and their owner locks (held while the folder is in use).
_BUFFER_LOCKS: dict[str, OwnerLock] = {}


def _release_buffer_lock(folder: str) -> None:
    lock = _BUFFER_LOCKS.pop(folder, None)
    if lock is not None:
        lock.release()


def remove_buffer_folder(folder: str | os.PathLike) -> None:
    """Remove a folder made by :func:`make_replay_buffer` and drop its owner lock (idempotent).

    :param folder: the folder :func:`make_replay_buffer` returned
    """
    shutil.rmtree(folder, ignore_errors=True)
    _release_buffer_lock(str(folder))


def make_replay_buffer(
    buffer_size: int, batch_size: int, root: str | os.PathLike | None = None
) -> tuple[TensorDictReplayBuffer, str]:
    """A replay buffer memory-mapped in a new folder, removed with the buffer (or earlier by
    :func:`remove_buffer_folder`).

    The folder is ``<root>/ccmbrl_mpc_buffer_<random>``. While it exists, this process holds
    an exclusive ``flock`` on its lock file ``<root>/.ccmbrl_mpc_buffer_<random>.lock``
    (dropped when the folder is removed or the process ends, also by ``kill -9``). A killed
    agent cannot remove its folder, so folders whose lock can be taken are removed here first —
    never judged by a process id, so the folders of agents in other containers (PID namespaces)
    sharing ``root`` are left alone while they run. Folders of older ccmbrl versions
    (``..._pid<pid>_...``, no lock file) are removed once untouched for an hour.

    :param buffer_size: capacity in transitions (the files are allocated on the first write)
    :param batch_size: the buffer's default sample size
    :param root: parent folder (default: the system's temporary folder)
    :return: ``(buffer, folder)``
    """
    root = Path(tempfile.gettempdir() if root is None else root)
    root.mkdir(parents=True, exist_ok=True)
    remove_stale_leftovers(root, [f"{BUFFER_PREFIX}*"])
    folder = root / f"{BUFFER_PREFIX}{os.urandom(8).hex()}"
    lock = OwnerLock.acquire(folder)  # before the folder exists: it is never seen unowned
    try:
        folder.mkdir(mode=0o700)
    except BaseException:
        lock.release()
        raise
    _BUFFER_LOCKS[str(folder)] = lock
    storage = LazyMemmapStorage(int(buffer_size), scratch_dir=str(folder))
    buffer = TensorDictReplayBuffer(storage=storage, batch_size=int(batch_size))
    weakref.finalize(buffer, remove_buffer_folder, str(folder))  # goes with the buffer
    return buffer, str(folder)


def transitions(
    observation_space: spaces.Box,
    action_space: spaces.Space,
    obs: Any,
    action: Any,
    next_obs: Any,
    reward: Any,
    terminated: Any,
    prev_action: Any = None,
) -> TensorDict:
    """A batch of transitions in the buffer's layout (raw env actions, as in datasets).

    :param observation_space: the env's observation space (its shape and dtype are used)
    :param action_space: the env's action space (Discrete: int64 ``(N,)``, Box: float32)
    :param obs: observations ``(N, *obs_shape)``
    :param action: env actions
    :param next_obs: next observations ``(N, *obs_shape)``
    :param reward: rewards ``(N,)``
    :param terminated: termination flags ``(N,)`` (not time-limit truncation)
    :param prev_action: model-space actions ``(N, m)`` taken before each ``obs``'s last frame
        (zeros at an episode's first step); ``None``: unknown, stored as NaN so a model that
        reads it refuses the rows (an offline dataset saved without it)
    :return: a TensorDict of batch size ``[N]``
    """
    if isinstance(action_space, spaces.Discrete):
        action = torch.as_tensor(np.asarray(action), dtype=torch.int64).reshape(-1)
    else:
        action = torch.as_tensor(np.asarray(action), dtype=torch.float32)
        action = action.reshape(-1, *action_space.shape)
    n, shape = action.shape[0], observation_space.shape
    m = space_action_dim(action_space)
    if prev_action is None:
        prev_action = torch.full((n, m), float("nan"))
    return TensorDict(
        obs=torch.as_tensor(np.asarray(obs, dtype=observation_space.dtype)).reshape(n, *shape),
        action=action,
        next_obs=torch.as_tensor(np.asarray(next_obs, dtype=observation_space.dtype)).reshape(
            n, *shape
        ),
        reward=torch.as_tensor(np.asarray(reward), dtype=torch.float32).reshape(n),
        terminated=torch.as_tensor(np.asarray(terminated), dtype=torch.bool).reshape(n),
        prev_action=torch.as_tensor(np.asarray(prev_action), dtype=torch.float32).reshape(n, m),
        batch_size=[n],
    )


def step_transitions(
    observation_space: spaces.Box,
    action_space: spaces.Space,
    obs: np.ndarray,
    actions: np.ndarray,
    new_obs: np.ndarray,
    rewards: np.ndarray,
    dones: np.ndarray,
    infos: list,
    prev_action: Any = None,
) -> TensorDict:
    """The transitions of one VecEnv step, with each finished episode's true last observation.

    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param obs: observations before the step ``(n_envs, *obs_shape)``
    :param actions: the actions taken
    :param new_obs: what ``step`` returned (reset observations for finished episodes)
    :param rewards: rewards ``(n_envs,)``
    :param dones: episode ends ``(n_envs,)``
    :param infos: the step's infos (``terminal_observation``, ``TimeLimit.truncated``)
    :param prev_action: model-space actions ``(n_envs, m)`` taken before ``obs`` (zeros where
        ``obs`` starts an episode)
    :return: a TensorDict of batch size ``[n_envs]``
    """
    # VecEnvs reset automatically: the true next observation of a finished episode is in info.
    next_obs = np.array(new_obs, copy=True)
    terminated = np.zeros(len(dones), dtype=bool)
    for i, done in enumerate(dones):
        if done:
            if infos[i].get("terminal_observation") is not None:
                next_obs[i] = infos[i]["terminal_observation"]
            terminated[i] = not infos[i].get("TimeLimit.truncated", False)
    return transitions(
        observation_space, action_space, obs, actions, next_obs, rewards, terminated, prev_action
    )


def add_dataset(
    buffer: TensorDictReplayBuffer,
    dataset: TransitionDataset,
    observation_space: spaces.Box,
    action_space: spaces.Space,
    chunk: int = 4096,
) -> None:
    """Copy an offline dataset of the same env into the buffer.

    :param buffer: the replay buffer
    :param dataset: a ``TransitionDataset`` collected on the agent's env
    :param observation_space: the agent's observation space
    :param action_space: the agent's action space
    :param chunk: transitions copied at a time (keeps the peak memory small)
    """
    if tuple(dataset.obs.shape[1:]) != tuple(observation_space.shape):
        raise ValueError(
            f"dataset observations of shape {tuple(dataset.obs.shape[1:])} do not match the "
            f"env's {observation_space.shape}: collect the dataset on this env"
        )
    if dataset.action_space != action_space:
        raise ValueError(
            f"dataset action space {dataset.action_space} does not match the env's "
            f"{action_space}: collect the dataset on this env"
        )
    n = len(dataset)
    reward = dataset.reward if dataset.reward is not None else torch.zeros(n)
    done = dataset.terminated if dataset.terminated is not None else torch.zeros(n, dtype=bool)
    prev = dataset.prev_action
    for i in range(0, n, chunk):
        j = min(n, i + chunk)
        buffer.extend(
            transitions(
                observation_space,
                action_space,
                dataset.obs[i:j],
                dataset.action[i:j],
                dataset.next_obs[i:j],
                reward[i:j],
                done[i:j],
                None if prev is None else prev[i:j],
            )
        )


def as_dataset(
    buffer: TensorDictReplayBuffer,
    observation_space: spaces.Box,
    action_space: spaces.Space,
    env_id: str | None = None,
) -> TransitionDataset:
    """The buffer's content as a ``TransitionDataset`` of memmap views (nothing is copied).

    :param buffer: the replay buffer
    :param observation_space: the agent's observation space
    :param action_space: the agent's action space
    :param env_id: recorded in the dataset
    :return: every transition stored so far (all of them once the buffer is full)
    """
    n = len(buffer)
    if n == 0:
        raise ValueError("the replay buffer is empty: step the env (learn) or pass dataset=...")
    # slicing a memmap TensorDict gives views into the files; torchrl exposes no public view
    td = buffer.storage._storage[:n]
    return TransitionDataset.from_tensors(
        obs=td["obs"],
        action=td["action"],
        next_obs=td["next_obs"],
        reward=td["reward"],
        terminated=td["terminated"],
        prev_action=td.get("prev_action", None),
        observation_space=observation_space,
        action_space=action_space,
        env_id=env_id,
        meta={"source": "MPCAgent.replay_buffer"},
    )


def setup_buffer(
    owner: Any,
    buffer_size: int,
    batch_size: int,
    dataset: TransitionDataset | None,
    observation_space: spaces.Box,
    action_space: spaces.Space,
) -> tuple[TensorDictReplayBuffer, str, weakref.finalize]:
    """The agent's replay buffer, seeded with ``dataset``; its files go with ``owner``.

    :param owner: the agent (its memmap folder is removed when it is collected, or at exit)
    :param buffer_size: capacity in transitions
    :param batch_size: the buffer's default sample size
    :param dataset: offline transitions to copy in first, or ``None``
    :param observation_space: the agent's observation space
    :param action_space: the agent's action space
    :return: ``(buffer, folder, cleanup)``
    """
    buffer, folder = make_replay_buffer(buffer_size, batch_size)
    # Remove the memmap files (and drop their lock) with the agent, or at interpreter exit.
    cleanup = weakref.finalize(owner, remove_buffer_folder, folder)
    if dataset is not None:
        add_dataset(buffer, dataset, observation_space, action_space)
    return buffer, folder, cleanup


def buffer_folder(path: Any, what: str) -> Path:
    """The folder ``save_replay_buffer`` / ``load_replay_buffer`` take, checked.

    :param path: the argument given
    :param what: the method's name, for the message
    :return: the folder's path
    """
    if hasattr(path, "read") or hasattr(path, "write"):
        raise TypeError(
            f"MPCAgent.{what} takes a folder path, not the file object {path!r}: the replay "
            "buffer is a TransitionDataset folder (raw arrays and a JSON header, no pickle)"
        )
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"MPCAgent.{what}(path={path!r}): pass a folder path (a str or Path)")
    return Path(path)


def check_buffer_dataset(
    dataset: TransitionDataset,
    source: Path,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    buffer_size: int,
    base_env_id: str | None,
) -> None:
    """Refuse a saved replay buffer of another env, other spaces, or too many transitions.

    :param dataset: the buffer read back (``TransitionDataset.load``)
    :param source: its folder, for the messages
    :param observation_space: the agent's observation space
    :param action_space: the agent's action space
    :param buffer_size: the agent's capacity
    :param base_env_id: the agent's base env, or ``None`` (not checked)
    """
    if base_env_id is not None:
        check_dataset_env(dataset, base_env_id)
    if dataset.observation_space != observation_space or dataset.action_space != action_space:
        raise ValueError(
            f"the replay buffer at {str(source)!r} has observation space "
            f"{dataset.observation_space} and action space {dataset.action_space}, but the agent "
            f"has {observation_space} and {action_space}: load the buffer saved with this agent"
        )
    if len(dataset) > buffer_size:
        raise ValueError(
            f"the replay buffer at {str(source)!r} holds {len(dataset)} transitions, more than "
            f"buffer_size={buffer_size}: load the agent with "
            f"MPCAgent.load(path, buffer_size={len(dataset)})"
        )
