"""The online pixel agent (``MPCAgent`` with its default pixel model, FrameAE) under SB3's tools:
the ``learn(progress_bar=True)`` bar with the current return, several envs (``make_vec_env``),
and ``EvalCallback`` / ``CheckpointCallback`` with a resume from the checkpoint.

Budgets are tiny (tens of steps, one autoencoder epoch, 16 planner samples): these tests check
correctness — buffer content, counts, shapes, files that load — not control quality.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.utils import safe_mean

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.agents import _logging as agent_logging
from ccmbrl.agents import mpc as mpc_module
from ccmbrl.models import FrameAE

PENDULUM = "ccmbrl/PixelPendulum-v1"
EPISODE = 20  # short episodes, so that a few dozen steps finish some


def _vec(n_envs: int = 1, seed: int = 0):
    return make_vec_env(
        PENDULUM, n_envs=n_envs, seed=seed, env_kwargs=dict(max_episode_steps=EPISODE)
    )


def _pixel_agent(env: Any, **kwargs: Any) -> MPCAgent:
    """The default pixel agent (FrameAE) at a tiny budget."""
    settings: dict[str, Any] = dict(
        learning_starts=40,
        train_freq=40,
        n_epochs=1,
        horizon=4,
        policy_kwargs=dict(hidden=32, dynamics_kwargs={"hidden": 16}),
        planner_kwargs=dict(num_samples=16, num_elites=4, iterations=1),
        seed=0,
        device="cpu",
    )
    settings.update(kwargs)
    return MPCAgent(env=env, **settings)


class StepRecorder(BaseCallback):
    """Keeps, for every VecEnv step of ``learn``, what the agent saw and did."""

    def __init__(self) -> None:
        super().__init__()
        self.steps: list[dict[str, Any]] = []
        self._obs: np.ndarray | None = None

    def _on_training_start(self) -> None:
        self._obs = np.array(self.model._last_obs, copy=True)

    def _on_step(self) -> bool:
        loc = self.locals
        self.steps.append(
            dict(
                obs=self._obs,
                actions=np.array(loc["actions"], copy=True),
                new_obs=np.array(loc["new_obs"], copy=True),
                rewards=np.array(loc["rewards"], copy=True),
                dones=np.array(loc["dones"], copy=True),
                infos=[dict(i) for i in loc["infos"]],
                num_timesteps=self.model.num_timesteps,
            )
        )
        self._obs = np.array(loc["new_obs"], copy=True)
        return True


# -- the progress bar ----------------------------------------------------------------------------
def test_progress_bar_postfix_carries_the_return_and_the_last_loss(monkeypatch) -> None:
    bars: list[agent_logging.ReturnProgressBarCallback] = []
    postfixes: list[str] = []

    class Recording(agent_logging.ReturnProgressBarCallback):
        def __init__(self) -> None:
            super().__init__()
            bars.append(self)

        def _on_training_end(self) -> None:
            postfixes.append(self.pbar.postfix)
            super()._on_training_end()

    monkeypatch.setattr(mpc_module, "ReturnProgressBarCallback", Recording)
    agent = _pixel_agent(_vec())
    assert isinstance(agent.world_model, FrameAE)  # the default pixel model
    agent.learn(3 * EPISODE, progress_bar=True)

    assert len(bars) == 1 and bars[0].pbar.n == 3 * EPISODE  # SB3's step count, as before
    postfix = postfixes[0]
    assert len(agent.ep_info_buffer) == 3
    mean_return = safe_mean([ep["r"] for ep in agent.ep_info_buffer])
    assert f"ep_rew_mean={mean_return:.1f}" in postfix
    # the last refit (at step 40) of the decoupled model: autoencoder and dynamics losses
    assert agent._n_updates == 1
    assert set(agent._last_fit_losses) == {"loss", "dynamics_loss"}
    assert all(np.isfinite(v) for v in agent._last_fit_losses.values())
    assert f"loss={agent._last_fit_losses['loss']:.4g}" in postfix
    assert f"dynamics_loss={agent._last_fit_losses['dynamics_loss']:.4g}" in postfix
    # the rich bar draws the postfix in its own column
    assert bars[0]._column.text == postfix


def test_progress_postfix_before_any_episode_or_refit() -> None:
    agent = _pixel_agent(_vec())
    assert agent_logging.progress_postfix(agent) == {}
    with pytest.warns(UserWarning, match="never trained"):
        agent.learn(EPISODE)  # one episode, no refit (learning_starts=40)
    items = agent_logging.progress_postfix(agent)
    assert set(items) == {"ep_rew_mean"}
    assert float(items["ep_rew_mean"]) == pytest.approx(agent.ep_info_buffer[0]["r"], abs=0.05)


def test_last_losses_reads_the_main_and_the_dynamics_fit() -> None:
    history = [
        {"train/loss": 3.0},
        {"train/loss": 2.0},
        {"dynamics/train/loss": 0.5},
        {"dynamics/train/loss": 0.25},
    ]
    assert agent_logging.last_losses(history) == {"loss": 2.0, "dynamics_loss": 0.25}
    assert agent_logging.last_losses([{"train/loss": 1.5}]) == {"loss": 1.5}


# -- several envs --------------------------------------------------------------------------------
def test_two_envs_buffer_order_refit_schedule_and_predict(monkeypatch) -> None:
    n_envs, total = 2, 2 * EPISODE + 12  # every env finishes one episode
    agent = _pixel_agent(_vec(n_envs), learning_starts=8, train_freq=10)
    fits: list[int] = []
    train = agent.train

    def counting_train() -> None:
        fits.append(agent.num_timesteps)
        train()

    monkeypatch.setattr(agent, "train", counting_train)
    starts: list[np.ndarray] = []
    predict = agent.predict

    def recording_predict(obs, state=None, episode_start=None, deterministic=False):
        starts.append(np.array(episode_start, copy=True))
        actions, state = predict(obs, state, episode_start, deterministic)
        assert actions.shape == (n_envs, 1)  # one action per env
        return actions, state

    monkeypatch.setattr(agent, "predict", recording_predict)
    recorder = StepRecorder()
    agent.learn(total, callback=recorder)

    steps = recorder.steps
    assert agent.num_timesteps == total and len(steps) == total // n_envs
    assert [s["num_timesteps"] for s in steps] == list(range(n_envs, total + 1, n_envs))
    # the refit schedule counts steps summed over the envs: learning_starts=8, then every 10
    assert fits == [8, 18, 28, 38, 48] and agent._n_updates == len(fits)
    assert agent._last_fit_timestep == 48

    # every env's transitions land in the buffer, step by step, env by env
    ds = agent.buffer_dataset()
    assert len(ds) == total
    terminal = 0
    for t, s in enumerate(steps):
        for i in range(n_envs):
            row = t * n_envs + i
            np.testing.assert_array_equal(ds.obs[row].numpy(), s["obs"][i])
            np.testing.assert_allclose(ds.action[row].numpy(), s["actions"][i])
            assert float(ds.reward[row]) == pytest.approx(float(s["rewards"][i]))
            if s["dones"][i]:  # the true last observation, not the reset one
                terminal += 1
                expected = s["infos"][i]["terminal_observation"]
                assert not bool(ds.terminated[row])  # a time limit: truncated, not terminated
            else:
                expected = s["new_obs"][i]
            np.testing.assert_array_equal(ds.next_obs[row].numpy(), expected)
    assert terminal == n_envs  # both envs ended an episode at step EPISODE

    # the random phase: one independent pink-noise stream per env
    random_actions = np.stack([s["actions"] for s in steps[: 8 // n_envs]])
    assert not np.allclose(random_actions[:, 0], random_actions[:, 1])
    # every MPC step got the episode starts of the previous step, per env
    mpc_steps = [t for t, s in enumerate(steps) if s["num_timesteps"] > 8]
    assert len(starts) == len(mpc_steps)
    for k, t in enumerate(mpc_steps):
        np.testing.assert_array_equal(starts[k], steps[t - 1]["dones"])
    assert sum(bool(start.any()) for start in starts) == 1  # the step after both episodes ended
    assert agent._episode_num == n_envs and len(agent.ep_info_buffer) == n_envs

    # predict on a VecEnv batch: one action per env, in the action space; a single obs: one
    monkeypatch.undo()
    obs = _vec(3, seed=1).reset()
    actions, _ = agent.predict(obs, episode_start=np.ones(3, bool), deterministic=True)
    assert actions.shape == (3, 1)
    assert all(agent.action_space.contains(a.astype(np.float32)) for a in actions)
    one, _ = agent.predict(obs[0], episode_start=np.array([True]), deterministic=True)
    assert one.shape == (1,)


# -- EvalCallback and CheckpointCallback with the pixel agent ------------------------------------
def test_eval_and_checkpoint_callbacks_with_the_pixel_agent(tmp_path) -> None:
    agent = _pixel_agent(_vec())
    eval_cb = EvalCallback(
        _vec(seed=5),
        eval_freq=40,
        n_eval_episodes=1,
        log_path=str(tmp_path / "eval"),
        best_model_save_path=str(tmp_path / "best"),
        verbose=0,
    )
    ckpt_cb = CheckpointCallback(
        save_freq=40, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True
    )
    agent.learn(80, callback=[eval_cb, ckpt_cb])
    assert agent.num_timesteps == 80 and agent._n_updates == 1  # one refit, at step 40

    with np.load(tmp_path / "eval" / "evaluations.npz") as npz:
        np.testing.assert_array_equal(npz["timesteps"], [40, 80])
        assert npz["results"].shape == (2, 1) and np.isfinite(npz["results"]).all()
        np.testing.assert_array_equal(npz["ep_lengths"], [[EPISODE], [EPISODE]])
    best = MPCAgent.load(tmp_path / "best" / "best_model.zip", env=_vec())
    assert best.num_timesteps in (40, 80) and isinstance(best.world_model, FrameAE)
    obs = _vec(seed=3).reset()
    action, _ = best.predict(obs, episode_start=np.array([True]), deterministic=True)
    assert action.shape == (1, 1) and best.action_space.contains(action[0].astype(np.float32))

    assert sorted(os.listdir(tmp_path / "ckpt")) == [
        "rl_model_40_steps.zip",
        "rl_model_80_steps.zip",
        "rl_model_replay_buffer_40_steps.pkl",
        "rl_model_replay_buffer_80_steps.pkl",
    ]
    at_80 = MPCAgent.load(tmp_path / "ckpt" / "rl_model_80_steps.zip", env=_vec())
    at_80.load_replay_buffer(tmp_path / "ckpt" / "rl_model_replay_buffer_80_steps.pkl")
    assert at_80.num_timesteps == 80 and at_80._n_updates == 1
    assert torch.equal(at_80.buffer_dataset().next_obs, agent.buffer_dataset().next_obs)
    for (k, v), (k2, v2) in zip(
        agent.policy.state_dict().items(), at_80.policy.state_dict().items()
    ):
        assert k == k2 and torch.equal(v, v2)

    # resume from the step-40 checkpoint: its 40 transitions, the refit schedule, on to 80
    resumed = MPCAgent.load(tmp_path / "ckpt" / "rl_model_40_steps.zip", env=_vec())
    resumed.load_replay_buffer(tmp_path / "ckpt" / "rl_model_replay_buffer_40_steps.pkl")
    assert resumed.num_timesteps == 40 and resumed._n_updates == 0
    assert torch.equal(resumed.buffer_dataset().obs, agent.buffer_dataset().obs[:40])
    resumed.learn(40, reset_num_timesteps=False)
    assert resumed.num_timesteps == 80 and len(resumed.replay_buffer) == 80
    assert resumed._n_updates == agent._n_updates and resumed._last_fit_timestep == 40
    assert torch.equal(resumed.buffer_dataset().obs[:40], agent.buffer_dataset().obs[:40])
