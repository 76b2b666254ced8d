"""SB3 conventions of MPCAgent: VecEnv wrappers, the learn() warning, what deterministic means."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecMonitor

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent

ENV = "ccmbrl/PixelPendulum-v1"
SMALL = dict(planner="random", planner_kwargs={"num_samples": 8}, horizon=2, seed=0)


def test_vec_frame_stack_is_refused_with_the_right_fix():
    venv = VecFrameStack(DummyVecEnv([lambda: gym.make(ENV)]), n_stack=2)
    shapes = r"VecFrameStack changes .* \(2, 48, 48\) to \(4, 48, 48\)"
    with pytest.raises(ValueError, match=shapes) as err:
        MPCAgent("E2C", venv, **SMALL)
    assert "frames=4" in str(err.value) and "DummyVecEnv" not in str(err.value)


def test_wrappers_that_keep_observations_are_fine():
    agent = MPCAgent("E2C", VecMonitor(DummyVecEnv([lambda: gym.make(ENV)])), **SMALL)
    assert agent.observation_space.shape == (2, 48, 48)


def test_learn_warns_when_it_will_never_train():
    agent = MPCAgent("E2C", ENV, learning_starts=50, **SMALL)
    with pytest.warns(UserWarning, match="never trained"):
        agent.learn(total_timesteps=5)
    agent = MPCAgent("E2C", ENV, learning_starts=4, train_freq=100, n_epochs=1, batch_size=4,
                     **SMALL)  # fmt: skip
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        agent.learn(total_timesteps=6)
    assert not [w for w in seen if "never trained" in str(w.message)]


def test_deterministic_changes_nothing_for_a_planner():
    agent = MPCAgent("E2C", ENV, learning_starts=0, **SMALL)
    env = gym.make(ENV)
    obs, _ = env.reset(seed=0)
    a_det, _ = agent.predict(obs, episode_start=np.array([True]), deterministic=True)
    a_sto, _ = agent.predict(obs, episode_start=np.array([True]), deterministic=False)
    assert np.array_equal(a_det, a_sto)
