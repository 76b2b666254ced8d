"""Your own env from pixels: a slider (a point mass on a rail) drawn as a moving square.

The state is a position and a velocity, not an angle, and ccmbrl ships no task for it: the agent
builds its general default pixel model (a flat keypoint code) and plans on its predicted return.

python examples/custom_pixel_env.py --timesteps 1500 --eval-episodes 10 [--frames 5] \
    [--agent-kwargs '{"terminal_value": true, "horizon": 5}']
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.envs import register_pixel_env

ENV_ID, PIXEL_ENV_ID = "user/Slider-v0", "user/PixelSlider-v0"


class Slider(gym.Env):
    """A unit mass on the rail [-1, 1], pushed by a force in [-1, 1]; reward −(x − 0.5)².

    The true state is ``self.state = (x, ẋ)``, which is what ``register_pixel_env`` renders.

    :param dt: time step in seconds
    :param render_mode: unused (the pixel wrapper renders from the state)
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, dt: float = 0.1, render_mode: str | None = None) -> None:
        self.dt, self.render_mode = dt, render_mode
        self.observation_space = spaces.Box(-np.inf, np.inf, (2,), np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.state = np.zeros(2)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start at rest somewhere left of the target."""
        super().reset(seed=seed)
        self.state = np.array([self.np_random.uniform(-0.8, 0.0), 0.0])
        return self.state.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Semi-implicit Euler step; the rail's ends stop the mass."""
        x, v = self.state
        v = float(np.clip(v + self.dt * float(np.clip(action[0], -1, 1)), -1.0, 1.0))
        x = float(np.clip(x + self.dt * v, -1.0, 1.0))
        self.state = np.array([x, v])
        return self.state.copy(), -((x - 0.5) ** 2), False, False, {}


def render_slider(state: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A 6-pixel square at the slider's position on a dark background.

    :param state: ``(x, ẋ)``
    :param size: image size ``(H, W)``
    :return: uint8 image ``(H, W)``
    """
    h, w = size
    img = np.zeros((h, w), np.uint8)
    col = int(round((float(state[0]) + 1) / 2 * (w - 7)))
    img[h // 2 - 3 : h // 2 + 3, col : col + 6] = 255
    return img


def register() -> None:
    """Register the base env and its pixel version (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=Slider, max_episode_steps=30)
    if PIXEL_ENV_ID not in gym.registry:
        register_pixel_env(PIXEL_ENV_ID, ENV_ID, size=(32, 32), renderer=render_slider)


def main() -> None:
    """Train the default agent on the pixel slider and compare it with random actions."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=1_500)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--frames",
        type=int,
        default=2,
        help="frames per observation; the velocity is read from all",
    )
    parser.add_argument(
        "--agent-kwargs",
        type=json.loads,
        default={},
        help="further MPCAgent arguments as JSON, e.g. '{\"terminal_value\": true}'",
    )
    args = parser.parse_args()
    if not isinstance(args.agent_kwargs, dict):
        parser.error(f"--agent-kwargs {args.agent_kwargs!r} must be a JSON object")
    torch.set_num_threads(1)  # planning is many small ops: one thread is fastest
    register()

    eval_env = Monitor(gym.make(PIXEL_ENV_ID, frames=args.frames))
    eval_env.action_space.seed(args.seed)
    n = args.eval_episodes
    random_returns = []
    for episode in range(n):
        eval_env.reset(seed=1_000 + episode)
        done, total = False, 0.0
        while not done:
            _, r, terminated, truncated, _ = eval_env.step(eval_env.action_space.sample())
            total, done = total + float(r), terminated or truncated
        random_returns.append(total)
    # the default pixel model reads the velocity from every frame (a slope over more than two)
    agent = MPCAgent(
        env=gym.make(PIXEL_ENV_ID, frames=args.frames), seed=args.seed, **args.agent_kwargs
    )
    print(f"world model: {type(agent.world_model).__name__} {agent.world_model.config()}")
    agent.learn(total_timesteps=args.timesteps)
    eval_env.reset(seed=1_000)
    mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=n, deterministic=True)
    print(f"random actions: {np.mean(random_returns):.2f} ± {np.std(random_returns):.2f}")
    print(f"MPCAgent after {args.timesteps} steps: {mean:.2f} ± {std:.2f} over {n} episodes")


if __name__ == "__main__":
    main()
