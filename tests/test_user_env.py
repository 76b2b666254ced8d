"""A user's own pixel env, registered as docs/custom-envs.md says, whose state is not an angle.

The slider is a point mass on a rail (state ``(x, ẋ)``, force in [-1, 1]) drawn as a square that
translates. ccmbrl ships no task for it, so whatever the agent builds comes from the general
defaults — the case where the pendulum's circle code used to be imposed (a position projected
onto a circle) and the β = 0 Gramian diagnostic took ``learn`` down.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.envs import register_pixel_env
from ccmbrl.models import FrameAE


class Slider(gym.Env):
    """A unit mass on a rail, pushed towards x = 0.5; the state lives in ``self.state``."""

    metadata = {"render_modes": []}

    def __init__(self, dt: float = 0.1, render_mode: str | None = None) -> None:
        self.dt, self.render_mode = dt, render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.state = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-0.8, 0.0), 0.0])
        return self.state.copy(), {}

    def step(self, action):
        x, v = self.state
        v = float(np.clip(v + self.dt * float(np.clip(action[0], -1, 1)), -1.0, 1.0))
        x = float(np.clip(x + self.dt * v, -1.0, 1.0))
        self.state = np.array([x, v])
        return self.state.copy(), -((x - 0.5) ** 2), False, False, {}


def render_slider(state: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A 6-pixel square at the slider's position on a dark background."""
    h, w = size
    img = np.zeros((h, w), np.uint8)
    col = int(round((float(state[0]) + 1) / 2 * (w - 7)))
    img[h // 2 - 3 : h // 2 + 3, col : col + 6] = 255
    return img


gym.register("user/Slider-v0", entry_point=Slider, max_episode_steps=30)
register_pixel_env("user/PixelSlider-v0", "user/Slider-v0", size=(32, 32), renderer=render_slider)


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
