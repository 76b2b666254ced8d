"""The previous action as part of the state: ``prev_action`` in the data and
``FrameAE(previous_action=True)``, filtered by the controllers (issue 17).

Gymnasium's CartPole moves the positions with the old velocities, so its next frame does not show
the push; the frame pair plus the action before the last frame is a state again.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl import evaluation as ev
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.models import FrameAE, WorldModel, to_model_action
from ccmbrl.planning import MPCController, RewardObjective, make_planner
from ccmbrl.recipes import fit_dynamics
from ccmbrl.training import dataset_tensors, fit

CARTPOLE = "ccmbrl/PixelCartPole-v1"
SHAPE = (2, 16, 16)


def _tiny(**options) -> FrameAE:
    torch.manual_seed(0)
    return FrameAE(SHAPE, 2, hidden=8, dynamics_kwargs={"hidden": 8}, **options)


def _obs(n: int = 5) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (n, *SHAPE), dtype=torch.uint8, generator=g)


# -- the data -------------------------------------------------------------------------------------
def test_uniform_samples_hold_the_history_action_that_moved_the_state_into_the_last_frame(
    monkeypatch,
):
    import ccmbrl.data.collection as collection

    def known(space, rng, shape):  # history action i % 2, transition action the other one
        n, f = shape
        history = np.arange(n) % 2
        return np.stack([history] * (f - 1) + [1 - history], 1)

    monkeypatch.setattr(collection, "_sample_actions", known)
    ds = collect(CARTPOLE, 12, seed=0)
    history = torch.as_tensor(np.arange(12) % 2)
    assert torch.equal(ds.action, 1 - history)
    assert ds.prev_action.dtype == torch.float32
    assert torch.equal(ds.prev_action, torch.eye(2)[history])
    one = collect(CARTPOLE, 4, seed=0, env_kwargs={"frames": 1})  # no history: zeros
    assert torch.equal(one.prev_action, torch.zeros(4, 2))


def test_rollouts_hold_the_action_before_each_step_and_zeros_at_episode_starts():
    ds = collect(CARTPOLE, 120, sampler="rollout", seed=0)
    cont = ds.continuity()
    prev = ds.prev_action
    first = torch.cat([torch.tensor([True]), ~cont[:-1]])  # rows that start an episode
    assert first.sum() >= 2  # random cart-pole episodes end within 120 steps
    assert torch.equal(prev[first], torch.zeros(int(first.sum()), 2))
    later = torch.nonzero(~first).reshape(-1)
    assert torch.equal(prev[later], to_model_action(ds.action_space, ds.action[later - 1]))


def test_prev_action_survives_save_and_load(tmp_path):
    ds = collect(CARTPOLE, 30, seed=1)
    loaded = TransitionDataset.load(ds.save(tmp_path / "d"))
    assert torch.equal(loaded.prev_action, ds.prev_action)
    assert torch.equal(dataset_tensors(_tiny_env_model(), loaded)["prev_action"], ds.prev_action)


def _tiny_env_model() -> FrameAE:
    env = gym.make(CARTPOLE)
    torch.manual_seed(0)
    model = FrameAE.for_env(env, hidden=8, previous_action=True)
    env.close()
    return model


# -- the model ------------------------------------------------------------------------------------
def test_the_latent_carries_the_action_and_the_transition_moves_the_new_one_in():
    plain, model = _tiny(), _tiny(previous_action=True)
    assert model.is_recurrent and not plain.is_recurrent
    n = plain.latent_dim
    assert model.latent_dim == n + 2 and model.frame_latent_dim == n
    obs, a_prev = _obs(), torch.eye(2)[[0, 1, 1, 0, 1]]
    z = model.update(model.init_belief(5), obs, a_prev)
    assert torch.equal(z[:, n:], a_prev)
    assert torch.allclose(z[:, :n], model.encode(obs).mean[:, :n])
    assert torch.equal(model.encode(obs).mean[:, n:], torch.zeros(5, 2))  # unknown: zeros
    a = torch.eye(2)[[1, 1, 0, 0, 0]]
    z_next = model.transition(z, a)
    assert torch.equal(z_next[:, n:], a)
    A, B = model.linearize(z, a)
    assert A.shape == (5, n + 2, n + 2) and B.shape == (5, n + 2, 2)
    assert torch.equal(A[:, n:], torch.zeros(5, 2, n + 2))
    assert torch.equal(B[:, n:], torch.eye(2).expand(5, 2, 2))
    assert model.decode(z).shape == (5, *SHAPE)


def test_training_reads_prev_action_and_the_model_saves_and_loads(tmp_path):
    ds = collect(CARTPOLE, 64, seed=0)
    model = _tiny_env_model()
    fit(model, ds, epochs=1, batch_size=32)
    fit_dynamics(model, ds, epochs=1, batch_size=32)
    latents = model.latent_transitions(dataset_tensors(model, ds))
    n = model.frame_latent_dim
    assert torch.equal(latents["obs"][:, n:], ds.prev_action)
    assert torch.equal(latents["next_obs"][:, n:], to_model_action(ds.action_space, ds.action))
    loaded = WorldModel.load(model.save(tmp_path / "m"))
    assert loaded.config()["previous_action"] is True and loaded.is_recurrent
    z = loaded.update(loaded.init_belief(3), ds.obs[:3], ds.prev_action[:3])
    a = ds.prev_action[3:6]
    assert torch.equal(loaded.transition(z, a), model.transition(z, a))


def test_data_without_prev_action_is_refused_with_the_fix():
    ds = collect(CARTPOLE, 16, seed=0)
    bare = TransitionDataset.from_tensors(
        obs=ds.obs, action=ds.action, next_obs=ds.next_obs,
        observation_space=ds.observation_space, action_space=ds.action_space,
    )  # fmt: skip
    model = _tiny_env_model()
    with pytest.raises(ValueError, match="prev_action.*ccmbrl.data.collect"):
        model.latent_transitions(dataset_tensors(model, bare))


@pytest.mark.parametrize("bad", [1, "yes", None])
def test_previous_action_must_be_a_bool(bad):
    with pytest.raises(ValueError, match="previous_action="):
        _tiny(previous_action=bad)


def test_latent_dim_counts_the_action_part():
    n = _tiny().latent_dim
    assert _tiny(previous_action=True, latent_dim=n + 2).latent_dim == n + 2
    with pytest.raises(ValueError, match=r"\+ action_dim"):
        _tiny(previous_action=True, latent_dim=n)


# -- the controllers ------------------------------------------------------------------------------
def _latent_mpc(model, env, planner):
    return ev.LatentMPC(model, planner, RewardObjective(model), env.action_space)


def _protocol_mpc(model, env, planner):  # what bench_control and the experiment scripts score
    return ev.mpc_controller(model, env, planner, "cartpole", cost=RewardObjective(model))


def _protocol_goal_mpc(model, env, planner):  # the protocol's latent goal cost
    return ev.mpc_controller(model, env, planner, "cartpole")


@pytest.mark.parametrize("build", [_latent_mpc, _protocol_mpc, _protocol_goal_mpc])
def test_the_evaluators_mpc_fills_the_latent_with_the_action_it_took(build):
    env = gym.make(CARTPOLE)
    model = _tiny_env_model()
    planner = make_planner("icem", horizon=3, num_samples=16, num_elites=4, iterations=1, seed=0)
    controller = build(model, env, planner)
    assert controller.filters  # not each frame encoded afresh with a zero previous action
    obs, info = env.reset(seed=0)
    controller.reset()
    taken = []
    for _ in range(3):
        action = controller.act(obs, info)
        taken.append(int(action))
        obs, _, _, _, info = env.step(action)
    belief = controller.controller.belief
    # the belief of the last act holds the action taken the step before it
    assert torch.equal(belief[0, model.frame_latent_dim :], torch.eye(2)[taken[1]])
    controller.reset()
    assert controller.controller.belief is None
    env.close()


def test_mpc_controller_treats_the_model_as_recurrent():
    model = _tiny_env_model()
    ctl = MPCController(model, make_planner("cem", horizon=2, seed=0), gym.spaces.Discrete(2))
    assert ctl.recurrent


# -- the agent ------------------------------------------------------------------------------------
def _agent(**kwargs):
    from ccmbrl.agents import MPCAgent

    env = gym.make(CARTPOLE, max_episode_steps=12)
    torch.manual_seed(0)
    model = FrameAE.for_env(env, hidden=8, previous_action=True, dynamics_kwargs={"hidden": 8})
    return MPCAgent(
        model, env, planner="cem", horizon=2, seed=0, learning_starts=20, train_freq=20,
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1), **kwargs,
    )  # fmt: skip


def test_the_agents_replay_buffer_holds_the_action_before_each_step(tmp_path):
    agent = _agent()
    agent.learn(45)
    data = agent.buffer_dataset()
    cont = data.continuity()
    first = torch.cat([torch.tensor([True]), ~cont[:-1]])
    assert torch.equal(data.prev_action[first], torch.zeros(int(first.sum()), 2))
    later = torch.nonzero(~first).reshape(-1)
    assert len(later) > 20
    assert torch.equal(data.prev_action[later], torch.eye(2)[data.action[later - 1]])
    # the buffer round trip keeps it, and so does the agent's own state for a resume
    agent.save_replay_buffer(tmp_path / "buffer")
    agent.save(tmp_path / "agent.zip")
    from ccmbrl.agents import MPCAgent

    env = gym.make(CARTPOLE, max_episode_steps=12)
    resumed = MPCAgent.load(tmp_path / "agent.zip", env=env, force_reset=False)
    resumed.load_replay_buffer(tmp_path / "buffer")
    assert torch.equal(resumed.buffer_dataset().prev_action, data.prev_action)
    assert np.array_equal(resumed._last_prev_actions, agent._last_prev_actions)


def test_the_first_planned_step_mid_episode_starts_from_the_last_random_action():
    from stable_baselines3.common.callbacks import BaseCallback

    seen = {}

    class Watch(BaseCallback):
        def _on_step(self) -> bool:
            t = self.model.num_timesteps
            seen[t] = int(np.asarray(self.locals["actions"]).reshape(-1)[0])
            if t == 21:  # the first planned step (learning_starts=20), step 9 of episode 2
                belief = self.model.policy.controller.belief
                seen["belief_action"] = belief[0, self.model.world_model.frame_latent_dim :]
            return True

    agent = _agent()
    agent.learn(22, callback=Watch())
    # the belief it planned from holds the random action taken before its observation
    assert torch.equal(seen["belief_action"], torch.eye(2)[seen[20]])


def test_take_over_needs_one_model_space_action_per_env():
    model = _tiny_env_model()
    ctl = MPCController(model, make_planner("cem", horizon=2, seed=0), gym.spaces.Discrete(2))
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        ctl.take_over(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        ctl.take_over(np.full((1, 2), np.nan))
    ctl.take_over(np.eye(2)[[1]])
    assert ctl.belief is not None


def test_a_buffer_seeded_without_prev_action_is_refused_by_the_model_that_reads_it():
    ds = collect(CARTPOLE, 30, seed=0)
    bare = TransitionDataset.from_tensors(
        obs=ds.obs, action=ds.action, next_obs=ds.next_obs, reward=ds.reward,
        terminated=ds.terminated, observation_space=ds.observation_space,
        action_space=ds.action_space, env_id=ds.env_id,
    )  # fmt: skip
    agent = _agent(dataset=bare)
    assert torch.isnan(agent.buffer_dataset().prev_action).all()
    with pytest.raises(ValueError, match="NaN \\(unknown\\) rows"):
        agent.learn(25)


# -- the env fact ---------------------------------------------------------------------------------
def test_the_cart_poles_record_says_its_frames_lag_and_the_default_pixel_model_reads_it():
    from ccmbrl.envs import get_env_record

    assert get_env_record("CartPole-v1").action_lag == 1  # explicit Euler
    for other in ("Pendulum-v1", "Acrobot-v1", "MountainCarContinuous-v0"):
        assert get_env_record(other).action_lag == 0
    cartpole = FrameAE.for_env(gym.make(CARTPOLE))
    pendulum = FrameAE.for_env(gym.make("ccmbrl/PixelPendulum-v1"))
    assert cartpole.previous_action and cartpole.is_recurrent
    assert not pendulum.previous_action and not pendulum.is_recurrent


@pytest.mark.parametrize("bad", [-1, 0.5, True, "1"])
def test_action_lag_must_be_a_whole_number_of_steps(bad):
    from ccmbrl.envs import EnvRecord

    with pytest.raises(ValueError, match="action_lag="):
        EnvRecord("Mine-v0", action_lag=bad)


def test_a_lag_the_model_cannot_carry_is_refused_with_the_reason():
    from ccmbrl.envs import EnvRecord

    with pytest.raises(ValueError, match="2 steps late.*recurrent model"):
        FrameAE.task_defaults(EnvRecord("Mine-v0", action_lag=2))
