"""Recurrent world models (issue 19): the controller carries a belief, data gives sequences.

The controller's side is checked with a mock recurrent model that records its calls; the data
side on hand-made and collected trajectories; the end-to-end side with the RSSM-style model of
``examples/recurrent_model.py`` (one training step, then ``MPCAgent.predict``).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.models import WorldModel
from ccmbrl.planning import MPCController, make_planner
from ccmbrl.training import fit

PENDULUM = "ccmbrl/PixelPendulum-v1"
_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "recurrent_model.py"
_spec = importlib.util.spec_from_file_location("recurrent_model_example", _EXAMPLE)
example = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(example)


class Recorder(WorldModel):
    """Belief ``(B, 2)``: column 0 counts the updates since the belief started, column 1 is
    the last action given; every ``init_belief`` / ``update`` call is recorded."""

    is_recurrent = True

    def __init__(self, obs_shape: tuple[int, ...] = (2, 4, 4), action_dim: int = 1) -> None:
        super().__init__(obs_shape, action_dim, 2)
        self.w = torch.nn.Parameter(torch.zeros(()))
        self.calls: list[tuple[str, Any]] = []

    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        z = self.preprocess(obs).flatten(-3).mean(-1, keepdim=True).repeat(1, 2)
        return torch.distributions.Normal(z, torch.ones_like(z))

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + a.sum(-1, keepdim=True) * torch.tensor([0.0, 1.0])

    def init_belief(self, batch: int) -> torch.Tensor:
        self.calls.append(("init", batch))
        return torch.zeros(batch, 2)

    def update(self, belief: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> Any:
        self.calls.append(("update", (belief.clone(), action.clone())))
        return torch.stack([belief[:, 0] + 1, action[:, 0]], 1)

    def loss(self, batch: Any) -> tuple[torch.Tensor, dict[str, Any]]:
        return self.w * 0, {"_z": self.encode(batch["obs"]).mean}


def _controller(model: WorldModel) -> MPCController:
    planner = make_planner("random", horizon=2, num_samples=8, seed=0)
    box = spaces.Box(-2.0, 2.0, (1,), np.float32)
    return MPCController(model, planner, box, objective="quadratic", goal_latent=torch.ones(2))


def test_controller_updates_the_belief_with_the_previous_action_and_resets_rows():
    model = Recorder()
    ctl = _controller(model)
    obs = np.zeros((2, 2, 4, 4), np.uint8)
    a1 = ctl.act(obs)
    assert model.calls[0] == ("init", 2)
    _, (belief, action) = model.calls[1]
    assert torch.equal(action, torch.zeros(2, 1))  # nothing taken before the first step
    a2 = ctl.act(obs)
    _, (belief, action) = model.calls[-1]
    assert torch.equal(belief[:, 0], torch.ones(2))  # carried, not re-initialised
    assert torch.allclose(action, torch.as_tensor(a1) / 2)  # model space: Box → [-1, 1]
    ctl.reset_episodes(np.array([True, False]))  # row 0 starts an episode
    ctl.act(obs)
    assert model.calls[-2] == ("init", 2)  # a fresh belief for the reset row only
    _, (belief, action) = model.calls[-1]
    assert belief[:, 0].tolist() == [0.0, 2.0]
    assert action[0, 0] == 0.0 and torch.isclose(action[1, 0], torch.as_tensor(a2[1, 0]) / 2)
    assert ctl.belief[:, 0].tolist() == [1.0, 3.0]
    ctl.reset_episodes(np.array([False, False]))  # nothing to reset: nothing changes
    ctl.reset()  # every row: the next step starts from init_belief again
    assert ctl.belief is None
    ctl.act(obs)
    assert model.calls[-2] == ("init", 2) and ctl.belief[:, 0].tolist() == [1.0, 1.0]
    ctl.act(obs[:1])  # another batch size: every row restarts
    assert model.calls[-2] == ("init", 1)


def test_goal_latent_of_a_recurrent_model_is_one_filter_step_and_keeps_the_belief():
    model = Recorder()
    ctl = _controller(model)
    obs = np.zeros((2, 2, 4, 4), np.uint8)
    ctl.act(obs)
    belief = ctl.belief.clone()
    z = ctl.encode(obs[:1])
    assert z.tolist() == [[1.0, 0.0]] and torch.equal(ctl.belief, belief)
    with pytest.raises(TypeError, match="filters its own belief.*drop encoder="):
        MPCController(model, make_planner("random", horizon=2), spaces.Box(-1, 1, (1,)), encoder=id)


def test_stateless_models_keep_no_belief():
    class Plain(Recorder):
        is_recurrent = False

    model = Plain()
    ctl = _controller(model)
    obs = np.full((1, 2, 4, 4), 255, np.uint8)
    ctl.act(obs)
    assert ctl.belief is None and ctl.previous_action is None
    assert not any(name == "update" for name, _ in model.calls)
    z = WorldModel.update(model, None, torch.as_tensor(obs), torch.zeros(1, 1))
    assert torch.equal(z, model.encode(obs).mean)  # the stateless default: a fresh encoding
    assert torch.equal(WorldModel.belief_latent(model, z), z)
    with pytest.raises(TypeError, match="not recurrent"):
        ctl.filter(obs)


def test_mpc_policy_carries_the_belief_and_resets_it_on_episode_start():
    env = gym.make(PENDULUM)
    model = Recorder(env.observation_space.shape)
    kwargs = dict(planner="random", planner_kwargs={"num_samples": 8}, objective="quadratic")
    agent = MPCAgent(model, env, horizon=2, seed=0, **kwargs)
    obs, _ = env.reset(seed=0)
    controller = agent.policy.controller
    for start in (True, False, False):
        action, _ = agent.predict(obs, episode_start=np.array([start]), deterministic=True)
    assert controller.belief[0, 0] == 3.0
    assert torch.isclose(controller.previous_action[0, 0], torch.as_tensor(action[0]) / 2)
    agent.predict(obs, episode_start=np.array([True]), deterministic=True)
    assert controller.belief[0, 0] == 1.0
    env.close()


def _dataset(obs: np.ndarray, next_obs: np.ndarray) -> TransitionDataset:
    n = len(obs)
    return TransitionDataset.from_tensors(
        obs=obs, action=np.zeros((n, 1), np.float32), next_obs=next_obs,
        observation_space=spaces.Box(0, 255, (2, 2, 2), np.uint8),
        action_space=spaces.Box(-1, 1, (1,), np.float32), meta={"sampler": "rollout"},
    )  # fmt: skip


def _frames(first: int, n: int) -> np.ndarray:
    """``n`` (2, 2)-pixel frames of values first, first + 1, …"""
    return np.arange(first, first + n, dtype=np.uint8)[:, None, None].repeat(2, 1).repeat(2, 2)


def _trajectory(frames: np.ndarray, breaks: tuple[int, ...] = ()) -> TransitionDataset:
    """Transitions along ``frames`` (both frames of an observation alike); a reset after each
    break (the next row's observation is not this row's next observation)."""
    obs, next_obs = frames[:-1, None].repeat(2, 1), frames[1:, None].repeat(2, 1)
    for b in breaks:
        obs[b + 1] = 255 - next_obs[b]
    return _dataset(obs, next_obs)


def test_sequences_are_continuous_windows_only():
    ds = _trajectory(_frames(0, 13), breaks=(4,))  # 12 transitions: rows 0..4, then 5..11
    idx = ds.sequences(3)
    assert idx[:, 0].tolist() == [0, 1, 2, 5, 6, 7, 8, 9]  # never across row 4 → 5
    assert (ds.next_obs[idx[:, :-1]] == ds.obs[idx[:, 1:]]).all()
    assert (idx[:, 1:] - idx[:, :-1] == 1).all()
    assert ds.td[idx].batch_size == torch.Size([8, 3])
    assert len(ds.sequences(1)) == 12
    ds.td["terminated"] = torch.zeros(12, dtype=torch.bool)
    ds.td["terminated"][7] = True  # a termination ends a window too
    idx = ds.sequences(3)
    assert not (idx[:, :-1] == 7).any() and (idx[:, -1] == 7).any()
    with pytest.raises(ValueError, match=r"no window of length=13.*sampler='rollout'"):
        ds.sequences(13)
    with pytest.raises(ValueError, match=r"length=0 must be a whole number >= 1"):
        ds.sequences(0)


def test_sequences_of_interleaved_envs_take_a_stride():
    a, b = _trajectory(_frames(0, 7)), _trajectory(_frames(100, 7))  # two envs, 6 steps each
    both = {k: torch.stack([a.td[k], b.td[k]], 1).flatten(0, 1) for k in ("obs", "next_obs")}
    ds = _dataset(both["obs"].numpy(), both["next_obs"].numpy())  # rows a0, b0, a1, b1, ...
    with pytest.raises(ValueError, match="no window of length=2.*stride=n_envs"):
        ds.sequences(2)
    idx = ds.sequences(3, stride=2)
    assert len(idx) == 2 * 4 and (ds.next_obs[idx[:, :-1]] == ds.obs[idx[:, 1:]]).all()


def test_collected_rollouts_have_sequences_and_uniform_data_is_refused():
    env = gym.make(PENDULUM, max_episode_steps=10)
    ds = collect(env, 30, sampler="rollout", seed=0)
    idx = ds.sequences(4)
    assert len(idx) == 3 * (10 - 3)  # never across the two resets
    assert torch.equal(ds.next_state[idx[:, :-1]], ds.state[idx[:, 1:]])
    uniform = collect(env, 16, seed=0)
    with pytest.raises(ValueError, match=r"sampler='uniform'.*no sequences.*sampler='rollout'"):
        uniform.sequences(4)
    uniform.meta.pop("sampler")  # the frames alone tell: independent transitions never chain
    assert not uniform.continuity().any()
    with pytest.raises(ValueError, match="sampler='uniform'"):
        fit(example.RecurrentLatent.for_env(env), collect(env, 16, seed=0), epochs=1)
    env.close()


def test_the_example_model_trains_on_windows_and_plans_inside_mpc_agent():
    env = gym.make(PENDULUM, dt=0.1, max_episode_steps=20)
    ds = collect(env, 24, sampler="rollout", seed=0)
    model = example.RecurrentLatent.for_env(env, latent_dim=8, embed=16, hidden=16)
    history = fit(model, ds, epochs=1, batch_size=64, seed=0)  # one step on every window
    assert history[-1]["train/n_updates"] == 1.0 and np.isfinite(history[-1]["train/loss"])
    with pytest.raises(ValueError, match=r"\(B, L, F, H, W\) windows"):
        model.loss({k: v[:4] for k, v in ds.td.items()})
    planner_kwargs = {"num_samples": 16, "num_elites": 4, "iterations": 1}
    agent = MPCAgent(model, env, horizon=3, seed=0, planner_kwargs=planner_kwargs)
    assert agent.policy.objective_name == "return"
    obs, _ = env.reset(seed=0)
    for start in (True, False):
        action, _ = agent.predict(obs, episode_start=np.array([start]), deterministic=True)
        obs, *_ = env.step(action)
    assert env.action_space.contains(np.asarray(action, np.float32).reshape(1))
    assert agent.policy.controller.belief.shape == (1, 8)
    env.close()
