"""Iterative LQR on a model's local linearisation.

iLQR needs more than a cost of action sequences: the model's linearisation along its nominal
trajectory and the objective's per-step derivatives. It gets them through one narrow,
explicit seam, :class:`~ccmbrl.planning.model_env.LocalDynamics` (``optimize(...,
dynamics=model_env.at(z0))``), instead of the model itself; it sets
:attr:`~ccmbrl.planning.Planner.needs_dynamics` so the controller knows to pass it.
"""

from __future__ import annotations

import torch

from ccmbrl.planning.base import CostFn, Planner, _check_float, _check_int, register_planner
from ccmbrl.planning.model_env import LocalDynamics, ModelActionSpace
from ccmbrl.planning.objectives import quadratize

__all__ = ["ILQR"]


@register_planner("ilqr")
class ILQR(Planner):
    """Iterative LQR on the model's local linearisation (how E2C and PCC control).

    Each iteration linearises the dynamics along the nominal trajectory (``dynamics.linearize``),
    quadratises the cost (exactly for :class:`QuadraticCost`, by autograd otherwise — then the
    cost must treat batch rows independently), runs the Riccati backward pass with
    Levenberg-Marquardt regularisation, and a batched line search over step sizes in which actions
    are clipped to [-1, 1]. A step is accepted only when it lowers the cost. Discrete action
    spaces are refused (there is no gradient through a choice). Deterministic: ``seed`` is accepted
    for a uniform interface. It costs its own rollouts with ``dynamics.cost`` rather than the
    cost function (which would roll the same actions out a second time).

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
        self.check_size()

    #: iLQR optimises on the model's linearisation: it is given a LocalDynamics.
    needs_dynamics = True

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

    @staticmethod
    def _quadratize(cost, zs, us):
        """Per-step derivatives of ``cost`` (:func:`ccmbrl.planning.objectives.quadratize`)."""
        return quadratize(cost, zs, us)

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

    def _optimise(
        self,
        cost_fn: CostFn,
        init: torch.Tensor,
        actions: ModelActionSpace,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor:
        if actions.discrete:
            raise TypeError(
                f"ILQR cannot plan over the Discrete action space ({actions.dim} choices): it "
                "needs continuous actions. Use make_planner('cem'), 'mppi' or 'random' instead"
            )
        if dynamics is None:
            raise TypeError(
                "ILQR optimises on the model's linearisation: pass dynamics=model_env.at(z0) "
                "(MPCController does), not only a cost function"
            )
        if getattr(dynamics.objective, "needs_start", False):
            raise TypeError(
                f"ILQR quadratises the cost per step and cannot use {dynamics.objective!r}, "
                "which needs the start latent: plan it with make_planner('mppi') or 'icem'"
            )
        z, low, high = dynamics.start, actions.low, actions.high
        B, H, m = init.shape
        u = init.clamp(low, high)
        zs = dynamics.rollout(u[:, None])  # z_1 … z_H, (B, 1, H, n)
        J = dynamics.cost(zs, u[:, None])[:, 0]
        zs = zs[:, 0]
        mu = torch.full((B,), self.reg, device=z.device)
        alphas = torch.tensor(self.step_sizes, device=z.device)
        for _ in range(self.iterations):
            x = torch.cat([z[:, None], zs[:, :-1]], 1)  # z_0 … z_{H-1}, where each action acts
            A, Bm = dynamics.linearize(x, u)
            A, Bm = A.detach(), Bm.detach()
            lz, lzz, lu, luu = dynamics.quadratize(zs, u)
            lzz = lzz.expand(B, H, *lzz.shape[-2:])
            luu = luu.expand(B, H, m, m)
            gains, ffs = self._backward(A, Bm, lz, lzz, lu, luu, mu)
            # Batched line search: every step size is one candidate row. A closed-loop rollout
            # (each action depends on where the previous one led), so it steps the model itself.
            L = alphas.shape[0]
            zt = z[:, None].expand(B, L, -1)
            new_u, new_z = [], []
            for k in range(H):
                dx = zt - x[:, k, None]
                du = alphas[None, :, None] * ffs[k][:, None] + dx @ gains[k].transpose(1, 2)
                uk = (u[:, k, None] + du).clamp(low, high)
                zt = dynamics.step(zt.reshape(B * L, -1), uk.reshape(B * L, m)).view(B, L, -1)
                new_u.append(uk)
                new_z.append(zt)
            cand_u, cand_z = torch.stack(new_u, 2), torch.stack(new_z, 2)
            Jc = dynamics.cost(cand_z, cand_u)
            Jbest, best = Jc.min(1)
            ok = Jbest < J
            rows = torch.arange(B, device=z.device)
            u = torch.where(ok[:, None, None], cand_u[rows, best], u)
            zs = torch.where(ok[:, None, None], cand_z[rows, best], zs)
            J = torch.where(ok, Jbest, J)
            mu = torch.where(ok, (mu * 0.1).clamp(min=1e-6), (mu * 10.0).clamp(max=1e6))
        return u
