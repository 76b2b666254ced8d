"""The model-environment: a world model, an objective and the action codec behind one rollout.

As in mbrl-lib's split, a :class:`LatentModelEnv` owns everything planners used to reach into the
model for: the dynamics (:class:`LatentDynamics`: ``transition``, ``linearize``, optional reward
and termination heads), the objective (:class:`~ccmbrl.planning.QuadraticCost` or
:class:`~ccmbrl.planning.RewardObjective`), the conversion between env actions and model
actions (a Box scaled to [-1, 1], a Discrete one-hot) and *the* latent rollout. Optimisers see
only a cost function of action sequences in a :class:`ModelActionSpace`; iLQR additionally gets
the narrow :class:`LocalDynamics` view (:meth:`LatentModelEnv.at`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.models.actions import from_model_action, space_action_dim, to_model_action
from ccmbrl.planning.objectives import quadratize

__all__ = ["LatentDynamics", "LatentModelEnv", "LocalDynamics", "ModelActionSpace"]

#: ``cost_fn(actions (B, S, H, m)) -> (B, S)``: what optimisers minimise (lower is better).
CostFn = Callable[[torch.Tensor], torch.Tensor]


@runtime_checkable
class LatentDynamics(Protocol):
    """All the model-environment needs of a model: sizes, ``transition`` and (iLQR)
    ``linearize``; ``reward`` / ``continuation`` heads are read by :class:`RewardObjective`."""

    action_dim: int
    latent_dim: int

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass(frozen=True)
class ModelActionSpace:
    """The set an optimiser searches, in model space: ``dim``-vectors inside the box
    ``[low, high]`` (an env Box, scaled), or one-hot choices among ``dim`` (an env Discrete).

    :param dim: model-side action size ``m``
    :param discrete: one-hot choices instead of a box
    :param low: lower bound of every box coordinate
    :param high: upper bound of every box coordinate
    """

    dim: int
    discrete: bool = False
    low: float = -1.0
    high: float = 1.0

    def __post_init__(self) -> None:
        dim = self.dim
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise ValueError(f"dim={self.dim!r} must be a positive integer (the action size m)")
        if not float(self.low) < float(self.high):
            raise ValueError(f"low={self.low!r} must be below high={self.high!r}")

    @property
    def kind(self) -> str:
        """``"discrete"`` or ``"box"``."""
        return "discrete" if self.discrete else "box"

    @classmethod
    def of(cls, space: gym.Space) -> ModelActionSpace:
        """The model-side counterpart of an env's action space.

        :param space: a Box with finite bounds, or a Discrete space
        :return: ``[-1, 1]^m`` for a Box, ``m`` one-hot choices for a Discrete
        """
        if isinstance(space, gym.spaces.Discrete):
            return cls(int(space.n), discrete=True)
        if isinstance(space, gym.spaces.Box):
            if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
                raise ValueError(
                    f"action space {space!r} is unbounded: planners sample inside the Box, so "
                    "give it finite low and high (e.g. wrap the env in "
                    "gymnasium.wrappers.ClipAction)"
                )
            return cls(space_action_dim(space))
        raise TypeError(
            f"action space {space!r} is not supported by the planners: use a "
            "gymnasium.spaces.Box or Discrete action space"
        )


def model_device(model: Any) -> torch.device:
    """The device a model's tensors live on (CPU for models that do not say).

    :param model: a world model or any :class:`LatentDynamics`
    :return: the device
    """
    device = getattr(model, "device", None)
    return device if isinstance(device, torch.device) else torch.device("cpu")


@runtime_checkable
class LocalDynamics(Protocol):
    """What a gradient-based optimiser (iLQR) gets besides the cost function, for one call:
    the start latents, the objective, and the model's rollout, step, linearisation and the
    objective's per-step derivatives. :meth:`LatentModelEnv.at` gives one."""

    start: torch.Tensor
    objective: Any

    def rollout(self, actions: torch.Tensor) -> torch.Tensor: ...

    def step(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...

    def cost(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor: ...

    def quadratize(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> tuple[torch.Tensor, ...]: ...


class LatentModelEnv:
    """A world model as an environment for planning: codec, objective and the one rollout.

    :param model: the dynamics (any :class:`LatentDynamics`, e.g. a world model or a
        ``StateOracle``)
    :param action_space: the env's action space (Box with finite bounds, or Discrete); its
        model-side size must be the model's ``action_dim``
    :param objective: what is minimised: ``objective(z_seq (B, S, H, n), a_seq (B, S, H, m))
        -> (B, S)``, called with ``start=z_0`` when it declares ``needs_start``
        (:class:`~ccmbrl.planning.RewardObjective`). ``None``: rollouts only.
    """

    def __init__(self, model: Any, action_space: gym.Space, objective: Any = None) -> None:
        self.actions = ModelActionSpace.of(action_space)
        if model.action_dim != self.actions.dim:
            raise ValueError(
                f"action space {action_space!r} has model-side size {self.actions.dim} but the "
                f"model was built with action_dim={model.action_dim}: plan with the env the "
                "model was built for"
            )
        self.model, self.action_space, self.objective = model, action_space, objective
        self.latent_dim = int(model.latent_dim)

    def __repr__(self) -> str:
        return (
            f"LatentModelEnv({type(self.model).__name__}, {self.action_space!r}, "
            f"objective={self.objective!r})"
        )

    @property
    def device(self) -> torch.device:
        """The model's device, read each time (a policy's ``.to(device)`` moves the model)."""
        return model_device(self.model)

    # -- the action codec: the one place env actions and model actions meet --------------------
    def to_model(self, action: Any) -> torch.Tensor:
        """Env actions → model actions ``(..., m)`` on the model's device.

        :param action: env actions ``(..., *space.shape)`` (Discrete: ``(...)``)
        :return: float32 model actions
        """
        return to_model_action(self.action_space, action, device=self.device)

    def from_model(self, action: torch.Tensor) -> np.ndarray:
        """Model actions ``(..., m)`` → env actions (inside the Box; Discrete: the argmax).

        :param action: model actions
        :return: env actions in the space's dtype (Discrete: int64)
        """
        return from_model_action(self.action_space, action)

    def check_latents(self, z: Any) -> torch.Tensor:
        """Latents as a float32 ``(B, n)`` tensor on the model's device, checked.

        :param z: latents ``(B, n)`` (numpy or torch)
        :return: the tensor
        """
        z = torch.as_tensor(z).to(device=self.device, dtype=torch.float32)
        if z.dim() != 2 or z.shape[1] != self.latent_dim:
            raise ValueError(
                f"latents of shape {tuple(z.shape)} must be (B, {self.latent_dim}): add a batch "
                "dimension, e.g. z[None]"
            )
        if not torch.isfinite(z).all():
            raise ValueError("latents contain NaN or inf: check the observation and the encoder")
        return z

    # -- the dynamics ---------------------------------------------------------------------------
    def step(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """One model step: the next latent mean for latents and model actions.

        :param z: latents ``(..., n)``
        :param a: model actions ``(..., m)``
        :return: next latents ``(..., n)``
        """
        return self.model.transition(z, a)

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The model's local linearisation ``(A, B)`` at ``(z, a)``.

        :param z: latents ``(..., n)``
        :param a: model actions ``(..., m)``
        :return: ``A (..., n, n)``, ``B (..., n, m)``
        """
        return self.model.linearize(z, a)

    def rollout(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The latent rollout: ``z_{k+1} = transition(z_k, a_k)`` for every candidate sequence.

        All ``B × S`` sequences advance together, time-major, so the only Python loop is over
        the horizon.

        :param z0: start latents ``(B, n)``
        :param actions: model-action sequences ``(B, S, H, m)``
        :return: ``z_1 … z_H`` per sequence, ``(B, S, H, n)``
        """
        B, S, H, m = actions.shape
        zt = z0.unsqueeze(1).expand(B, S, z0.shape[1]).reshape(B * S, -1)
        steps = actions.permute(2, 0, 1, 3).reshape(H, B * S, m)  # contiguous per step
        out = []
        for k in range(H):
            zt = self.model.transition(zt, steps[k])
            out.append(zt)
        return torch.stack(out, 0).view(H, B, S, -1).permute(1, 2, 0, 3)

    # -- the objective --------------------------------------------------------------------------
    def cost(self, z_seq: torch.Tensor, a_seq: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
        """The objective of sequences whose latents are already known.

        :param z_seq: ``z_1 … z_H`` ``(B, S, H, n)``
        :param a_seq: model actions ``(B, S, H, m)``
        :param start: ``z_0`` ``(B, n)``, for objectives that need it (the predicted return)
        :return: costs ``(B, S)``
        """
        objective = self.objective
        if objective is None:
            raise TypeError(
                "this LatentModelEnv has no objective: build it with objective=QuadraticCost(...) "
                "or RewardObjective(model)"
            )
        if getattr(objective, "needs_start", False):
            c = objective(z_seq, a_seq, start=start)
        else:
            c = objective(z_seq, a_seq)
        B, S = a_seq.shape[:2]
        if tuple(c.shape) != (B, S):
            raise ValueError(
                f"cost returned shape {tuple(c.shape)}, expected (B, S) = {(B, S)}: sum over "
                "the horizon and the latent dimensions"
            )
        return c

    def evaluate(self, z0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Costs of candidate action sequences rolled out from ``z0`` (lower is better).

        Termination is masked by the objective: the predicted return counts a step's reward
        only while no earlier step is predicted to terminate (:class:`RewardObjective`).

        :param z0: start latents ``(B, n)``
        :param actions: model-action sequences ``(B, S, H, m)``
        :return: costs ``(B, S)``
        """
        return self.cost(self.rollout(z0, actions), actions, z0)

    def at(self, z0: torch.Tensor) -> LocalDynamics:
        """This model-env bound to start latents: the cost function and the derivatives of one
        planning call.

        :param z0: start latents ``(B, n)`` (see :meth:`check_latents`)
        :return: a :class:`LocalDynamics`, callable as the cost function of action sequences
        """
        return _Started(self, z0)


class _Started:
    """A :class:`LatentModelEnv` at fixed start latents (see :meth:`LatentModelEnv.at`)."""

    def __init__(self, env: LatentModelEnv, start: torch.Tensor) -> None:
        self.env, self.start, self.objective = env, start, env.objective

    def __call__(self, actions: torch.Tensor) -> torch.Tensor:
        return self.env.evaluate(self.start, actions)

    def rollout(self, actions: torch.Tensor) -> torch.Tensor:
        return self.env.rollout(self.start, actions)

    def step(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.env.step(z, a)

    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.env.linearize(z, a)

    def cost(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        return self.env.cost(z_seq, a_seq, self.start)

    def quadratize(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return quadratize(self.objective, z_seq, a_seq)
