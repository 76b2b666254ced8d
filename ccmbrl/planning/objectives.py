"""Planning objectives: what a planner minimises over a sequence of latents and actions.

Two objectives share one interface, ``objective(z_seq, a_seq) -> (B, S)`` costs:

- :class:`QuadraticCost` — the paper's latent quadratic ``Σ (z − z_g)ᵀQ(z − z_g) + aᵀRa``;
- :class:`RewardObjective` — minus the return predicted by the model's reward head (as PETS,
  PlaNet and TD-MPC plan). It needs the start latent as well (``needs_start = True``): the
  planner then calls ``objective(z_seq, a_seq, start=z_0)``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

__all__ = ["Objective", "QuadraticCost", "RewardObjective", "check_cost_weight", "quadratize"]


@runtime_checkable
class Objective(Protocol):
    """What planners minimise: costs ``(B, S)`` of latents ``(B, S, H, n)`` and actions
    ``(B, S, H, m)`` (``z_seq`` holds ``z_1 … z_H``, the latents after each action).

    An objective with ``needs_start = True`` is also given ``start`` ``(B, n)``, the latent the
    sequences start from.
    """

    def __call__(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor: ...


def _tensor(value: Any) -> torch.Tensor:
    """float32 tensor of numbers, arrays or tensors (kept on their device, detached)."""
    if torch.is_tensor(value):
        return value.detach().to(torch.float32)
    return torch.as_tensor(np.asarray(value, dtype=np.float32))


def check_cost_weight(value: Any, name: str) -> torch.Tensor:
    """A quadratic cost weight, checked: finite, and positive semi-definite (a scalar or diagonal
    ``>= 0``, a square matrix whose symmetric part has no negative eigenvalue), so no planned
    sequence is rewarded for growing without bound. The one check of ``Q`` / ``R`` weights
    (:class:`QuadraticCost`, the agent's ``cost_Q`` / ``cost_R``, the evaluator's ``state_R``).

    :param value: scalar, vector (a diagonal) or square matrix
    :param name: the argument's name, for the message (e.g. ``"cost_R"``)
    :return: the weight as a float32 tensor
    """
    try:
        w = _tensor(value)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"{name}={value!r} is not a number or an array of numbers ({err}): pass a scalar, "
            "a vector (diagonal) or a square matrix"
        ) from None
    if w.dim() > 2 or not torch.isfinite(w).all():
        raise ValueError(
            f"{name}={value!r} must be a finite scalar, vector (diagonal) or square matrix"
        )
    if w.dim() == 2 and w.shape[0] != w.shape[1]:
        raise ValueError(f"{name} has shape {tuple(w.shape)}: a weight matrix must be square")
    if w.dim() < 2 and (w < 0).any():
        raise ValueError(
            f"{name}={value!r} must be non-negative: a negative weight rewards ever larger "
            f"{'actions' if 'R' in name else 'distances'}; pass e.g. {name}=0.01"
        )
    if w.dim() == 2:
        sym = 0.5 * (w + w.T).double()
        low = float(torch.linalg.eigvalsh(sym).min()) if w.numel() else 0.0
        if low < -1e-6 * max(1.0, float(sym.abs().max())):
            raise ValueError(
                f"{name}={value!r} is not positive semi-definite (smallest eigenvalue of its "
                f"symmetric part {low:.4g}): pass a PSD matrix, e.g. a diagonal of weights >= 0"
            )
    return w


def _quad(x: torch.Tensor, w: torch.Tensor, name: str) -> torch.Tensor:
    """``xᵀ W x`` over the last dim for a scalar, diagonal (vector) or full matrix ``W``."""
    if w.dim() == 0:
        return (x * x).sum(-1) * w
    if w.shape[0] != x.shape[-1]:
        raise ValueError(
            f"{name} has size {w.shape[0]} but the vectors it weighs have size {x.shape[-1]}"
        )
    if w.dim() == 1:
        return (x * x * w).sum(-1)
    return ((x @ w) * x).sum(-1)


def _as_matrix(w: torch.Tensor, size: int) -> torch.Tensor:
    if w.dim() == 0:
        return w * torch.eye(size, dtype=w.dtype, device=w.device)
    return torch.diag(w) if w.dim() == 1 else w


class QuadraticCost(nn.Module):
    """``Σ_k (z_k − z_g)ᵀ Q (z_k − z_g) + a_kᵀ R a_k`` over a planned sequence, in model space.

    ``z_k`` are the predicted latents after each action (``z_1 … z_H``) and ``a_k`` the
    model-space actions (``a_0 … a_{H-1}``). A module, so it moves with ``.to(device)`` and is
    saved in a state dict.

    :param goal_latent: goal ``(n,)``, or one goal per batch row ``(B, n)``
    :param Q: state weight: scalar, diagonal ``(n,)`` or matrix ``(n, n)``
    :param R: action weight: scalar, diagonal ``(m,)`` or matrix ``(m, m)``
    """

    def __init__(self, goal_latent: Any, Q: Any = 1.0, R: Any = 0.01) -> None:
        super().__init__()
        goal = _tensor(goal_latent)
        if goal.dim() not in (1, 2) or not torch.isfinite(goal).all():
            raise ValueError(
                f"goal_latent of shape {tuple(goal.shape)} must be a finite (n,) or (B, n) "
                "latent, e.g. model.encode(goal_obs).mean"
            )
        self.register_buffer("goal", goal)
        self.register_buffer("Q", check_cost_weight(Q, "Q"))
        self.register_buffer("R", check_cost_weight(R, "R"))

    def _goal(self, z: torch.Tensor) -> torch.Tensor:
        g = self.goal.to(device=z.device, dtype=z.dtype)
        if g.shape[-1] != z.shape[-1]:
            raise ValueError(
                f"goal_latent has size {g.shape[-1]} but latents have size {z.shape[-1]}: "
                "encode the goal with the same model"
            )
        if g.dim() == 2:
            if g.shape[0] != z.shape[0]:
                raise ValueError(
                    f"goal_latent has {g.shape[0]} rows but the batch has {z.shape[0]}: pass one "
                    "goal (n,) or one per row"
                )
            g = g.view(g.shape[0], *([1] * (z.dim() - 2)), g.shape[1])
        return g

    def forward(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """Total cost of each sequence.

        :param z_seq: predicted latents ``(B, S, H, n)``
        :param a_seq: model-space actions ``(B, S, H, m)``
        :return: costs ``(B, S)``
        """
        dz = z_seq - self._goal(z_seq)
        q = self.Q.to(z_seq.device, z_seq.dtype)
        r = self.R.to(a_seq.device, a_seq.dtype)
        return (_quad(dz, q, "Q") + _quad(a_seq, r, "R")).sum(-1)

    def quadratize(
        self, z_seq: torch.Tensor, a_seq: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Exact per-step derivatives for iLQR: ``(l_z, l_zz, l_a, l_aa)``.

        :param z_seq: latents ``(B, H, n)``
        :param a_seq: actions ``(B, H, m)``
        :return: gradients ``(B, H, n)``, ``(B, H, m)`` and Hessians ``(n, n)``, ``(m, m)``
            broadcastable to ``(B, H, ·, ·)``
        """
        n, m = z_seq.shape[-1], a_seq.shape[-1]
        Q = _as_matrix(self.Q.to(z_seq.device, z_seq.dtype), n)
        R = _as_matrix(self.R.to(a_seq.device, a_seq.dtype), m)
        if Q.shape[0] != n or R.shape[0] != m:
            raise ValueError(f"Q {tuple(Q.shape)} / R {tuple(R.shape)} do not fit n={n}, m={m}")
        Qs, Rs = Q + Q.T, R + R.T
        lz = (z_seq - self._goal(z_seq)) @ Qs.T
        return lz, Qs, a_seq @ Rs.T, Rs


class RewardObjective:
    """Minus the predicted (discounted) return: ``−Σ_k γ^k c_{<k} r̂(z_k, a_k, z_{k+1})``, and
    with a ``terminal_value`` also ``− γ^H c_{<H} V(z_H)``.

    ``r̂`` is the model's reward head (:meth:`ccmbrl.models.WorldModel.reward`) and ``c_{<k}`` the
    product of its predicted continuation probabilities before step ``k``
    (:meth:`ccmbrl.models.WorldModel.continuation`, 1 for models without termination). This is
    the env's own objective, so no goal latent and no latent weighting is needed. ``V`` is what
    the return after the horizon is worth (:func:`ccmbrl.planning.fit_value`), for tasks whose
    reward lies further away than a plan looks.

    :param model: a world model with a reward head (``model.has_reward``)
    :param discount: per-step discount γ in (0, 1]
    :param terminal_value: ``V(z) -> (...)`` of latents ``(..., n)`` (a
        :class:`~ccmbrl.planning.LatentValue`), or ``None``
    """

    needs_start = True

    def __init__(self, model: Any, discount: float = 1.0, terminal_value: Any = None) -> None:
        if not getattr(model, "has_reward", False):
            raise TypeError(
                f"{type(model).__name__} has no reward head: plan with "
                "QuadraticCost(goal_latent) instead, or use a model with reward=True"
            )
        if not (isinstance(discount, (int, float)) and 0.0 < float(discount) <= 1.0):
            raise ValueError(f"discount={discount!r} must be a number in (0, 1]")
        if terminal_value is not None and not callable(terminal_value):
            raise TypeError(
                f"terminal_value={terminal_value!r} is not callable: pass a LatentValue "
                "(ccmbrl.planning.fit_value) or None"
            )
        self.model = model
        self.discount = float(discount)
        self.terminal_value = terminal_value

    def __repr__(self) -> str:
        value = "" if self.terminal_value is None else ", terminal_value"
        return f"RewardObjective({type(self.model).__name__}, discount={self.discount}{value})"

    def __call__(
        self, z_seq: torch.Tensor, a_seq: torch.Tensor, start: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Costs ``(B, S)``.

        :param z_seq: latents after each action ``(B, S, H, n)``
        :param a_seq: model-space actions ``(B, S, H, m)``
        :param start: the start latents ``(B, n)``
        :return: minus the predicted return of each sequence
        """
        if start is None:
            raise ValueError("RewardObjective needs the start latent: call it with start=z_0")
        B, S, H, n = z_seq.shape
        z0 = start.to(z_seq.dtype)[:, None, None, :].expand(B, S, 1, n)
        z_prev = torch.cat([z0, z_seq[:, :, :-1]], 2)
        r = self.model.reward(z_prev, a_seq, z_seq)
        cont = self.model.continuation(z_prev, a_seq, z_seq)
        alive = None
        if cont is not None:  # reward of step k counts only if no earlier step terminated
            alive = torch.cumprod(cont, -1)
            r = r * torch.cat([torch.ones_like(alive[..., :1]), alive[..., :-1]], -1)
        if self.discount < 1.0:
            r = r * self.discount ** torch.arange(H, device=r.device, dtype=r.dtype)
        ret = r.sum(-1)
        if self.terminal_value is not None:  # the return after the horizon, if still running
            v = self.terminal_value(z_seq[:, :, -1]).to(ret.dtype) * self.discount**H
            ret = ret + (v if alive is None else v * alive[..., -1])
        return -ret


def quadratize(
    objective: Any, z_seq: torch.Tensor, a_seq: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-step derivatives ``(l_z, l_zz, l_a, l_aa)`` of an objective along one trajectory.

    Exact for objectives with a ``quadratize`` method (:class:`QuadraticCost`); otherwise by
    autograd (``torch.func``), keeping only the per-step diagonal blocks of the trajectory
    Hessian, so the objective must treat batch rows independently.

    :param objective: ``objective(z_seq (B, S, H, n), a_seq (B, S, H, m)) -> (B, S)``
    :param z_seq: latents ``z_1 … z_H`` ``(B, H, n)``
    :param a_seq: model actions ``(B, H, m)``
    :return: gradients ``(B, H, n)``, ``(B, H, m)`` and Hessians broadcastable to
        ``(B, H, n, n)``, ``(B, H, m, m)``
    """
    if hasattr(objective, "quadratize"):
        return objective.quadratize(z_seq, a_seq)

    def single(zr, ur):
        return objective(zr[None, None], ur[None, None])[0, 0]

    lz, lu = torch.func.vmap(torch.func.grad(single, argnums=(0, 1)))(z_seq, a_seq)
    (hzz, _), (_, huu) = torch.func.vmap(torch.func.hessian(single, argnums=(0, 1)))(z_seq, a_seq)
    # Per-step diagonal blocks (B, H, n, n) / (B, H, m, m) of the trajectory Hessian.
    lzz = torch.diagonal(hzz, dim1=1, dim2=3).permute(0, 3, 1, 2)
    luu = torch.diagonal(huu, dim1=1, dim2=3).permute(0, 3, 1, 2)
    return lz, lzz, lu, luu
