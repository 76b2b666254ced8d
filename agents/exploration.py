"""Random actions for the agent's first ``learning_starts`` steps, white or coloured in time.

White noise (``action_space.sample()``) jitters in place: on MountainCarContinuous-v0 1,000
uniform random steps never reach the flag and rarely leave the valley, so a model fitted on them
knows nothing of the hills. Coloured (1/f^β) noise keeps pushing one way for a while — pink noise
(β = 1) is the exploration default of Eberhard et al. 2023, "Pink noise is all you need" — and
measured here reached the flag in 4 of 5 episodes of 1,000 steps (β = 2: 3 of 5; white: 0 of 5).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.models.actions import from_model_action, space_action_dim
from ccmbrl.planning import colored_noise

__all__ = ["ColoredActionSampler", "check_exploration_beta"]


def check_exploration_beta(beta: float) -> float:
    """Validate a spectral exponent of the exploration noise.

    :param beta: β ≥ 0
    :return: β as a float
    """
    if isinstance(beta, bool) or not (
        isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0
    ):
        raise ValueError(
            f"exploration_beta={beta!r} must be a finite number >= 0 (0: white noise, "
            "1: pink, the default)"
        )
    return float(beta)


class ColoredActionSampler:
    """Random actions with a 1/f^β power spectrum over time, one stream per env.

    A Box action is a unit-variance coloured Gaussian scaled to the half-range of the box and
    clipped to it; a Discrete action is the arg-max of one coloured channel per choice (so a
    choice persists for a while). ``beta = 0`` draws uniformly, as ``action_space.sample()``
    does for a bounded space, from the sampler's own generator (the space's is left alone).

    :param action_space: the env's action space (Box or Discrete)
    :param beta: spectral exponent β ≥ 0 (0 white, 1 pink, 2 red)
    :param n_envs: number of parallel envs (one independent stream each)
    :param seed: seed of the streams
    :param block: length of the noise blocks drawn at a time (the lowest frequency is 1 / block)
    """

    def __init__(
        self,
        action_space: gym.Space,
        beta: float = 1.0,
        n_envs: int = 1,
        seed: int | None = None,
        block: int = 1000,
    ) -> None:
        if not isinstance(action_space, (gym.spaces.Box, gym.spaces.Discrete)):
            raise TypeError(f"action space {action_space!r} is not a Box or Discrete space")
        self.action_space, self.beta = action_space, check_exploration_beta(beta)
        self.n_envs, self.block = int(n_envs), int(block)
        self._channels = space_action_dim(action_space)
        if isinstance(action_space, gym.spaces.Box) and not action_space.is_bounded():
            raise ValueError(
                f"action space {action_space!r} is unbounded: random actions need finite bounds"
            )
        self._g = torch.Generator().manual_seed(0 if seed is None else int(seed))
        self._rng = np.random.default_rng(seed)
        self._noise = np.zeros((self.n_envs, 0, self._channels), np.float32)
        self._t = 0

    def sample(self) -> np.ndarray:
        """The next action of every env, stacked ``(n_envs, *action_shape)``.

        :return: actions in the env's action space
        """
        space = self.action_space
        if self.beta == 0.0:
            if isinstance(space, gym.spaces.Discrete):
                n = self._rng.integers(0, int(space.n), self.n_envs)
                return (n + int(space.start)).astype(space.dtype)
            a = self._rng.uniform(space.low, space.high, (self.n_envs, *space.shape))
            return a.astype(space.dtype)
        if self._t >= self._noise.shape[1]:
            noise = colored_noise(self.beta, (self.n_envs, self._channels), self.block, self._g)
            self._noise, self._t = noise.transpose(1, 2).numpy(), 0
        x = self._noise[:, self._t]
        self._t += 1
        # the model-side action codec: a clipped, rescaled Box value or a Discrete arg-max
        return from_model_action(space, torch.from_numpy(x))
