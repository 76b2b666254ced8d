"""Env actions <-> model actions: a Box scaled to [-1, 1], a Discrete one-hot.

Every world model and planner works in model space; these are the only conversions.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn


def space_action_dim(space: gym.Space) -> int:
    """Size of an action inside a model: the Box's flat size, or the number of Discrete choices.

    :param space: the env's action space
    :return: the model-side action size ``m``
    """
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape))
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )


def to_model_action(
    space: gym.Space, action: Any, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Env actions -> model actions: a Box scaled to [-1, 1], a Discrete one-hot.

    :param space: the env's action space
    :param action: env actions, shape ``(..., *space.shape)`` for a Box or ``(...)`` for Discrete
    :param device: device of the returned tensor
    :return: float32 tensor of shape ``(..., m)``
    """
    if isinstance(space, gym.spaces.Discrete):
        a = torch.as_tensor(np.asarray(action) if not torch.is_tensor(action) else action)
        a = a.to(device=device, dtype=torch.long) - int(space.start)
        return nn.functional.one_hot(a, int(space.n)).to(torch.float32)
    if isinstance(space, gym.spaces.Box):
        a = torch.as_tensor(action, dtype=torch.float32, device=device)
        low = torch.as_tensor(space.low, dtype=torch.float32, device=device).reshape(-1)
        high = torch.as_tensor(space.high, dtype=torch.float32, device=device).reshape(-1)
        a = a.reshape(*a.shape[: a.dim() - len(space.shape)], -1)
        return (2.0 * (a - low) / (high - low) - 1.0).clamp(-1.0, 1.0)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )


def from_model_action(space: gym.Space, action: torch.Tensor) -> np.ndarray:
    """Model actions -> env actions: [-1, 1] rescaled to the Box, or the argmax for Discrete.

    :param space: the env's action space
    :param action: model actions of shape ``(..., m)``
    :return: env actions as a numpy array
    """
    a = action.detach().cpu()
    if isinstance(space, gym.spaces.Discrete):
        return (a.argmax(-1) + int(space.start)).numpy().astype(np.int64)
    if isinstance(space, gym.spaces.Box):
        low = torch.as_tensor(space.low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(space.high, dtype=torch.float32).reshape(-1)
        env_a = low + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)
        return env_a.reshape(*a.shape[:-1], *space.shape).numpy().astype(space.dtype)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )
