"""Iterative LQR on a model's local linearisation."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.planning.base import (
    CostFn,
    LatentDynamics,
    Planner,
    _check_float,
    _check_int,
    register_planner,
)

__all__ = ["ILQR"]


@register_planner("ilqr")
class ILQR(Planner):
    """Iterative LQR on the model's local linearisation (how E2C and PCC control).

    Each iteration linearises the dynamics along the nominal trajectory (``model.linearize``),
    quadratises the cost (exactly for :class:`QuadraticCost`, by autograd otherwise — then the
    cost must treat batch rows independently), runs the Riccati backward pass with
    Levenberg-Marquardt regularisation, and a batched line search over step sizes in which actions
    are clipped to [-1, 1]. A step is accepted only when it lowers the cost. Discrete action
    spaces are refused (there is no gradient through a choice). Deterministic: ``seed`` is accepted
    for a uniform interface.

    :param iterations: linearise-and-improve rounds per call
    :param horizon: planned steps
    :param seed: unused (iLQR draws no random numbers)
    :param warm_start: start from the previous solution shifted by one step
    :param reg: initial regularisation μ added to the action Hessian
    :param step_sizes: line-search step sizes tried together
    """

    def __init__(
        self,
        iterations: int = 10,
        *,
        horizon: int = 10,
        seed: int | None = None,
        warm_start: bool = True,
        reg: float = 1e-3,
        step_sizes: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.03),
    ) -> None:
        super().__init__(horizon=horizon, seed=seed, warm_start=warm_start)
        self.iterations = _check_int(iterations, "iterations")
        self.reg = _check_float(reg, "reg", 0.0)
        steps = tuple(float(s) for s in step_sizes)
        if not steps or any(not (0.0 < s <= 1.0) for s in steps):
            raise ValueError(f"step_sizes={step_sizes!r} must be numbers in (0, 1]")
        self.step_sizes = steps
        self._check_size()

    def plan_bytes(self, rows: int, latent_dim: int, action_dim: int) -> tuple[int, str]:
        """iLQR's working set: per step the linearisation ``(A, B)``, the Riccati terms and the
        line search's candidates (see :meth:`Planner.plan_bytes`).

        :param rows: batch rows planned together
        :param latent_dim: ``n``
        :param action_dim: ``m``
        :return: ``(bytes, a formula naming the factors)``
        """
        H, n, m, L = self.horizon, latent_dim, action_dim, len(self.step_sizes)
        per_step = 4 * (n + m) ** 2 + 2 * n * (n + m) + 4 * L * (n + m)
        formula = (
            f"{rows} rows × horizon={H} × (4·(latent {n} + action {m})² + 2·{n}·{n + m} + "
            f"4·{L} step sizes·{n + m}) × 4 bytes"
        )
        return 4 * rows * H * per_step, formula

    def plan(
        self, model: LatentDynamics, z: Any, cost: CostFn, action_space: gym.Space
    ) -> np.ndarray:
        """See :meth:`Planner.plan`; raises ``TypeError`` on a Discrete action space."""
        if isinstance(action_space, gym.spaces.Discrete):
            raise TypeError(
                f"ILQR cannot plan over the Discrete action space {action_space!r}: it needs "
                "continuous actions. Use make_planner('cem'), 'mppi' or 'random' instead"
            )
        if getattr(cost, "needs_start", False):
            raise TypeError(
                f"ILQR quadratises the cost per step and cannot use {cost!r}, which needs the "
                "start latent: plan it with make_planner('mppi') or 'icem'"
            )
        return super().plan(model, z, cost, action_space)

    @staticmethod
    def _quadratize(cost, zs, us):
        if hasattr(cost, "quadratize"):
            return cost.quadratize(zs, us)

        def single(zr, ur):
            return cost(zr[None, None], ur[None, None])[0, 0]

        lz, lu = torch.func.vmap(torch.func.grad(single, argnums=(0, 1)))(zs, us)
        (hzz, _), (_, huu) = torch.func.vmap(torch.func.hessian(single, argnums=(0, 1)))(zs, us)
        # Per-step diagonal blocks (B, H, n, n) / (B, H, m, m) of the trajectory Hessian.
        lzz = torch.diagonal(hzz, dim1=1, dim2=3).permute(0, 3, 1, 2)
        luu = torch.diagonal(huu, dim1=1, dim2=3).permute(0, 3, 1, 2)
        return lz, lzz, lu, luu

    @staticmethod
    def _backward(A, Bm, lz, lzz, lu, luu, mu):
        """Riccati recursion: feedback gains ``K_k`` (B, m, n) and feed-forwards ``k_k`` (B, m)."""
        B, H, n, m = Bm.shape
        eye = torch.eye(m, device=A.device)
        # Riccati recursion in the joint (z, a) form: Q = Fᵀ V F + l, with F = [A B].
        F = torch.cat([A, Bm], -1)
        FT = F.transpose(-1, -2)
        lbig = torch.zeros(B, H, n + m, n + m, device=A.device)
        lbig[:, :, n:, n:] = luu
        eye_n = torch.eye(n, device=A.device).expand(B, n, n)
        zeros_n = torch.zeros(B, n, 1, device=A.device)
        Vx, Vxx = lz[:, -1, :, None], lzz[:, -1]
        gains, ffs = [None] * H, [None] * H
        for k in reversed(range(H)):
            qv = FT[:, k] @ Vx
            qv = torch.cat([qv[:, :n], qv[:, n:] + lu[:, k, :, None]], 1)
            Qbig = FT[:, k] @ Vxx @ F[:, k] + lbig[:, k]
            Quu, Qux = Qbig[:, n:, n:], Qbig[:, n:, :n]
            rhs = -torch.cat([qv[:, n:], Qux], -1)
            if m == 1:  # a scalar division is ~10x cheaper than a batched solve
                sol = rhs / (Quu + mu[:, None, None])
            else:
                sol = torch.linalg.solve(Quu + mu[:, None, None] * eye, rhs)
            kff, K = sol[..., :1], sol[..., 1:]
            # V(z) = Q(z, K z + k): with M = [I; K], g = [0; k]
            M, g = torch.cat([eye_n, K], 1), torch.cat([zeros_n, kff], 1)
            MT = M.transpose(1, 2)
            Vxx, Vx = MT @ Qbig @ M, MT @ (Qbig @ g + qv)
            Vxx = 0.5 * (Vxx + Vxx.transpose(1, 2))
            if k > 0:  # the state cost of z_k, charged where the previous action led
                Vx, Vxx = Vx + lz[:, k - 1, :, None], Vxx + lzz[:, k - 1]
            gains[k], ffs[k] = K, kff[..., 0]
        return gains, ffs

    def _optimise(self, model, z, cost, init, kind):
        B, H, m = init.shape
        u = init.clamp(-1.0, 1.0)
        zt, zs = z, []
        for k in range(H):
            zt = model.transition(zt, u[:, k])
            zs.append(zt)
        zs = torch.stack(zs, 1)  # z_1 … z_H
        J = cost(zs[:, None], u[:, None])[:, 0]
        mu = torch.full((B,), self.reg, device=z.device)
        alphas = torch.tensor(self.step_sizes, device=z.device)
        for _ in range(self.iterations):
            x = torch.cat([z[:, None], zs[:, :-1]], 1)  # z_0 … z_{H-1}, where each action acts
            A, Bm = model.linearize(x, u)
            A, Bm = A.detach(), Bm.detach()
            lz, lzz, lu, luu = self._quadratize(cost, zs, u)
            lzz = lzz.expand(B, H, *lzz.shape[-2:])
            luu = luu.expand(B, H, m, m)
            gains, ffs = self._backward(A, Bm, lz, lzz, lu, luu, mu)
            # Batched line search: every step size is one candidate row.
            L = alphas.shape[0]
            zt = z[:, None].expand(B, L, -1)
            new_u, new_z = [], []
            for k in range(H):
                dx = zt - x[:, k, None]
                du = alphas[None, :, None] * ffs[k][:, None] + dx @ gains[k].transpose(1, 2)
                uk = (u[:, k, None] + du).clamp(-1.0, 1.0)
                zt = model.transition(zt.reshape(B * L, -1), uk.reshape(B * L, m)).view(B, L, -1)
                new_u.append(uk)
                new_z.append(zt)
            cand_u, cand_z = torch.stack(new_u, 2), torch.stack(new_z, 2)
            Jc = cost(cand_z, cand_u)
            Jbest, best = Jc.min(1)
            ok = Jbest < J
            rows = torch.arange(B, device=z.device)
            u = torch.where(ok[:, None, None], cand_u[rows, best], u)
            zs = torch.where(ok[:, None, None], cand_z[rows, best], zs)
            J = torch.where(ok, Jbest, J)
            mu = torch.where(ok, (mu * 0.1).clamp(min=1e-6), (mu * 10.0).clamp(max=1e6))
        return u
