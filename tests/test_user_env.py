"""A user's own pixel env, registered as docs/custom-envs.md says, whose state is not an angle.

The slider (examples/custom_pixel_env.py) is a point mass on a rail (state ``(x, ẋ)``, force in
[-1, 1]) drawn as a square that translates. ccmbrl ships no task for it, so whatever the agent
builds comes from the general defaults — the case where the pendulum's circle code used to be
imposed (a position projected onto a circle) and the β = 0 Gramian diagnostic took ``learn``
down.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.models import FrameAE

_spec = importlib.util.spec_from_file_location(
    "custom_pixel_env", Path(__file__).parents[1] / "examples" / "custom_pixel_env.py"
)
custom_pixel_env = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(custom_pixel_env)
custom_pixel_env.register()


def test_the_default_pixel_model_of_an_env_without_a_task_is_a_flat_code() -> None:
    env = gym.make("user/PixelSlider-v0")
    model = FrameAE.for_env(env)
    assert not model.config()["circle"]  # a translation is not projected onto a circle
    assert model.latent_dim == 2 * model.position_dim


def test_the_default_agent_learns_on_a_users_own_pixel_env() -> None:
    torch.manual_seed(0)
    agent = MPCAgent(
        env="user/PixelSlider-v0",
        learning_starts=60,
        train_freq=60,
        n_epochs=1,
        horizon=5,
        planner_kwargs=dict(num_samples=16, num_elites=4, iterations=1),
        policy_kwargs=dict(hidden=32, dynamics_kwargs={"hidden": 16}),
        seed=0,
    )
    assert isinstance(agent.world_model, FrameAE) and not agent.world_model.circle
    agent.learn(150)  # two fits: the first, then a refit on the grown buffer
    assert agent.num_timesteps == 150 and agent._n_updates == 2
    obs, _ = gym.make("user/PixelSlider-v0").reset(seed=1)
    action, _ = agent.predict(obs, deterministic=True)
    assert agent.action_space.contains(action)
    logged = agent.logger.name_to_value
    assert all(np.isfinite(v) or np.isnan(v) for v in logged.values() if isinstance(v, float))
