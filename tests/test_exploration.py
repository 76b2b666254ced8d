"""The agent's random phase (coloured exploration noise) and its refit recipe."""

import gymnasium as gym
import numpy as np
import pytest

import ccmbrl  # noqa: F401  (registers the env ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.agents.exploration import ColoredActionSampler
from ccmbrl.data import collect
from ccmbrl.models import FrameAE
from ccmbrl.recipes import train_model

BOX = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))


def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float((x[1:] * x[:-1]).mean() / x.var())


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0])
def test_box_actions_lie_in_the_box_and_repeat_with_the_seed(beta):
    a = np.stack([ColoredActionSampler(BOX, beta, n_envs=3, seed=0).sample() for _ in range(1)])
    s1, s2 = ColoredActionSampler(BOX, beta, 3, seed=4), ColoredActionSampler(BOX, beta, 3, seed=4)
    x1 = np.stack([s1.sample() for _ in range(300)])
    x2 = np.stack([s2.sample() for _ in range(300)])
    assert a.shape == (1, 3, 2) and x1.shape == (300, 3, 2) and x1.dtype == np.float32
    np.testing.assert_array_equal(x1, x2)
    assert all(BOX.contains(x) for x in x1.reshape(-1, 2))
    assert np.unique(x1[:, 0, 0]).size > 100  # not stuck at the bounds


def test_coloured_actions_are_smoother_than_white_and_streams_differ():
    white = np.stack([ColoredActionSampler(BOX, 0.0, seed=0).sample() for _ in range(1)])
    assert white.shape == (1, 1, 2)
    s0, s1 = ColoredActionSampler(BOX, 0.0, seed=0), ColoredActionSampler(BOX, 1.0, seed=0)
    w = np.stack([s0.sample() for _ in range(2000)])[:, 0, 0]
    p = np.stack([s1.sample() for _ in range(2000)])[:, 0, 0]  # spans two noise blocks
    assert abs(_lag1(w)) < 0.1 < 0.5 < _lag1(p)
    two = ColoredActionSampler(BOX, 1.0, n_envs=2, seed=0)
    x = np.stack([two.sample() for _ in range(200)])
    assert not np.allclose(x[:, 0], x[:, 1])


def test_discrete_actions_persist_and_cover_every_choice():
    space = gym.spaces.Discrete(3, start=1)
    s = ColoredActionSampler(space, 2.0, seed=0)
    x = np.array([s.sample()[0] for _ in range(1000)])
    assert set(np.unique(x)) == {1, 2, 3}
    assert (x[1:] == x[:-1]).mean() > 0.8  # a choice persists (white noise: 1/3)


def test_bad_exploration_beta_is_refused():
    with pytest.raises(ValueError, match="exploration_beta=-1"):
        MPCAgent("MLP", "Pendulum-v1", exploration_beta=-1, seed=0, device="cpu")
    with pytest.raises(ValueError, match="exploration_beta"):
        ColoredActionSampler(BOX, float("nan"))
    with pytest.raises(TypeError, match="Box or Discrete"):
        ColoredActionSampler(gym.spaces.MultiBinary(2))


def test_the_agents_random_phase_uses_the_sampler():
    agent = MPCAgent(
        "MLP",
        "Pendulum-v1",
        learning_starts=50,
        exploration_beta=2.0,
        policy_kwargs=dict(hidden=8),
        n_epochs=1,
        seed=0,
        device="cpu",
    )
    with pytest.warns(UserWarning, match="learning_starts"):
        agent.learn(50)  # random phase only
    actions = agent.buffer_dataset().action.numpy().reshape(-1)
    assert actions.shape == (50,)
    assert _lag1(actions) > 0.5  # red noise, not uniform samples


def test_refits_use_the_recipes_refit_epochs():
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    ds = collect(env, 64, seed=0)
    model = FrameAE.for_env(env, hidden=16, dynamics_kwargs={"hidden": 8})
    first = train_model(model, ds, seed=0, epochs=None, dynamics_epochs=2, batch_size=64)
    again = train_model(model, ds, seed=0, refit=True, batch_size=64)
    main = [h for h in again if not any(k.startswith("dynamics/") for k in h)]
    inner = [h for h in again if any(k.startswith("dynamics/") for k in h)]
    assert len(main) == FrameAE.train_defaults["refit_epochs"]
    assert len(inner) == FrameAE.train_defaults["refit_dynamics_epochs"]
    assert len([h for h in first if not any(k.startswith("dynamics/") for k in h)]) == 15


def test_a_recipe_with_refit_dynamics_reinit_refits_fresh_latent_dynamics():
    class Fresh(FrameAE):
        train_defaults = {**FrameAE.train_defaults, "refit_dynamics_reinit": True}

    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    ds = collect(env, 64, seed=0)
    kept = []
    for cls in (FrameAE, Fresh):
        model = cls.for_env(env, hidden=16, dynamics_kwargs={"hidden": 8})
        train_model(model, ds, seed=0, epochs=1, dynamics_epochs=1, batch_size=64)
        inner = model.dynamics
        train_model(model, ds, seed=0, refit=True, stages="later")
        kept.append(model.dynamics is inner)
    assert kept == [True, False]  # the default continues its weights; reinit builds new ones
