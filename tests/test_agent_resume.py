"""Issue 21, resumable by default: an MPCAgent killed mid-``learn`` resumes from its checkpoints.

The child process learns with ``CheckpointCallback(save_replay_buffer=True)`` and is killed with
SIGKILL after its last checkpoint; the zip and the buffer folder it left are loaded without
unpickling, and ``learn(reset_num_timesteps=False)`` continues the step count and the refit
schedule. Same seed, same single env: the killed run's first half is the uninterrupted run's.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.data import TransitionDataset

EPISODE = 25
TOTAL = 200  # 8 episodes; refits at 50, 100, 150
HALF = 100  # the checkpoint the killed run leaves (an episode boundary)
HERE = Path(__file__).resolve().parent


def make_env() -> gym.Env:
    """The cheap state env of these tests (Pendulum, 25-step episodes)."""
    return gym.make("Pendulum-v1", max_episode_steps=EPISODE)


def make_agent() -> MPCAgent:
    """A small MLP agent that refits every 50 steps."""
    return MPCAgent(
        "MLP",
        make_env(),
        learning_starts=50,
        train_freq=50,
        n_epochs=2,
        horizon=5,
        planner_kwargs=dict(num_samples=32, num_elites=4, iterations=1),
        policy_kwargs=dict(hidden=32),
        seed=0,
        device="cpu",
    )


CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

    sys.path.insert(0, sys.argv[1])
    from test_agent_resume import HALF, TOTAL, make_agent

    folder = Path(sys.argv[2])

    class Hang(BaseCallback):
        # ten steps after the last checkpoint: say so, then wait to be killed mid-learn
        def _on_step(self) -> bool:
            if self.num_timesteps == HALF + 10:
                (folder / "ready").touch()
                time.sleep(120)
            return True

    checkpoint = CheckpointCallback(
        save_freq=HALF, save_path=str(folder), name_prefix="mpc", save_replay_buffer=True
    )
    make_agent().learn(TOTAL, callback=[checkpoint, Hang()])
    """
)


def _kill_after_checkpoint(folder: Path) -> None:
    env = {**os.environ, "TMPDIR": str(folder)}  # the killed run's buffer files stay in tmp_path
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(HERE), str(folder)], env=env)
    try:
        deadline = time.monotonic() + 120
        while not (folder / "ready").exists():
            assert child.poll() is None, f"the learning child exited early ({child.returncode})"
            assert time.monotonic() < deadline, "the learning child never reached its checkpoint"
            time.sleep(0.05)
        os.kill(child.pid, signal.SIGKILL)
        assert child.wait(timeout=30) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def _arrays(ds: TransitionDataset, n: int | None = None) -> dict[str, torch.Tensor]:
    fields = ("obs", "action", "next_obs", "reward", "terminated")
    return {k: getattr(ds, k)[:n].clone() for k in fields}


@pytest.fixture(scope="module")
def uninterrupted() -> MPCAgent:
    """The same agent learning ``TOTAL`` steps in one go."""
    return make_agent().learn(TOTAL)


def test_killed_learn_resumes_from_its_checkpoint(tmp_path, uninterrupted):
    _kill_after_checkpoint(tmp_path)
    zip_file = tmp_path / f"mpc_{HALF}_steps.zip"
    buffer_folder = tmp_path / f"mpc_replay_buffer_{HALF}_steps.pkl"  # SB3's name; a dataset
    assert buffer_folder.is_dir() and not (tmp_path / f"mpc_{TOTAL}_steps.zip").exists()

    agent = MPCAgent.load(zip_file, env=make_env())  # default: never unpickles
    agent.load_replay_buffer(buffer_folder)
    saved = TransitionDataset.load(buffer_folder)
    assert len(agent.replay_buffer) == len(saved) == HALF
    for key, value in _arrays(saved).items():
        assert torch.equal(_arrays(agent.buffer_dataset())[key], value), key
    assert agent.num_timesteps == HALF
    assert (agent._n_updates, agent._last_fit_timestep) == (1, 50)  # the 100-step refit is next
    assert [ep["l"] for ep in agent.ep_info_buffer] == [EPISODE] * (HALF // EPISODE)

    agent.learn(TOTAL - HALF, reset_num_timesteps=False)
    assert agent.num_timesteps == uninterrupted.num_timesteps == TOTAL
    assert agent._n_updates == uninterrupted._n_updates == 3  # refits at 50, 100, 150
    assert agent._last_fit_timestep == uninterrupted._last_fit_timestep == 150
    assert len(agent.replay_buffer) == len(uninterrupted.replay_buffer) == TOTAL
    # the killed run was the uninterrupted one up to its checkpoint: same transitions, returns
    ours, theirs = agent.buffer_dataset(), uninterrupted.buffer_dataset()
    for key, value in _arrays(theirs, HALF).items():
        assert torch.equal(_arrays(ours, HALF)[key], value), key
    returns = [ep["r"] for ep in agent.ep_info_buffer]
    reference = [ep["r"] for ep in uninterrupted.ep_info_buffer]
    assert len(returns) == len(reference) == TOTAL // EPISODE
    np.testing.assert_allclose(returns[:4], reference[:4], rtol=1e-5)
    # after the resume the env restarts from its seed, so episodes differ; the returns do not
    low, high = min(reference), max(reference)
    spread = high - low
    assert low - 0.25 * spread <= np.mean(returns[4:]) <= high + 0.25 * spread


def test_replay_buffer_round_trip_and_refusals(tmp_path, uninterrupted):
    folder = tmp_path / "buffer"
    uninterrupted.save_replay_buffer(folder)
    assert not any(p.read_bytes()[:1] == b"\x80" for p in folder.rglob("*") if p.is_file())
    fresh = make_agent()
    assert len(fresh.replay_buffer) == 0
    fresh.load_replay_buffer(folder)
    assert len(fresh.replay_buffer) == TOTAL
    assert torch.equal(fresh.buffer_dataset().next_obs, uninterrupted.buffer_dataset().next_obs)
    other = MPCAgent("MLP", gym.make("MountainCarContinuous-v0"), seed=0, device="cpu",
                     horizon=2, planner_kwargs=dict(num_samples=8, num_elites=2))  # fmt: skip
    with pytest.raises(ValueError, match="recorded on 'Pendulum-v1'.*given for 'Mountain"):
        other.load_replay_buffer(folder)
    with (
        open(tmp_path / "f.pkl", "wb") as f,
        pytest.raises(TypeError, match="folder path, not the file object"),
    ):
        fresh.save_replay_buffer(f)
    small = MPCAgent.load(_saved(uninterrupted, tmp_path), env=make_env(), buffer_size=10)
    with pytest.raises(ValueError, match="more than buffer_size=10.*buffer_size=200"):
        small.load_replay_buffer(folder)


def _saved(agent: MPCAgent, folder: Path) -> Path:
    path = folder / "agent.zip"
    agent.save(path)
    return path
