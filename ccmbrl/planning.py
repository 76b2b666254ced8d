"""Model-predictive control in a world model's latent space: one planner interface, batched.

Every planner optimises a sequence of ``horizon`` model-space actions (Box scaled to [-1, 1],
Discrete one-hot) through ``model.transition`` against a cost, and returns the first action of the
best sequence as env actions. Samples, candidates and line-search steps are batched tensors: there
is no Python loop over samples, only over the horizon and the optimiser's iterations.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ccmbrl.models.base import WorldModel, from_model_action, space_action_dim
from ccmbrl.oracle import StateOracle, default_horizon, goal_state_for

__all__ = [
    "CEM",
    "ILQR",
    "MPPI",
    "PLANNERS",
    "Planner",
    "QuadraticCost",
    "RandomShooting",
    "StateOracle",
    "default_horizon",
    "goal_state_for",
    "make_planner",
]

CostFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


# -- cost -----------------------------------------------------------------------------------------
def _tensor(value: Any) -> torch.Tensor:
    """float32 tensor of numbers, arrays or tensors (kept on their device, detached)."""
    if torch.is_tensor(value):
        return value.detach().to(torch.float32)
    return torch.as_tensor(np.asarray(value, dtype=np.float32))


def _weight(value: Any, name: str) -> torch.Tensor:
    w = _tensor(value)
    if w.dim() > 2 or not torch.isfinite(w).all():
        raise ValueError(
            f"{name}={value!r} must be a finite scalar, vector (diagonal) or square matrix"
        )
    if w.dim() == 2 and w.shape[0] != w.shape[1]:
        raise ValueError(f"{name} has shape {tuple(w.shape)}: a weight matrix must be square")
    if w.dim() < 2 and (w < 0).any():
        raise ValueError(f"{name}={value!r} must be non-negative")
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
        self.register_buffer("Q", _weight(Q, "Q"))
        self.register_buffer("R", _weight(R, "R"))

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


# -- planners -------------------------------------------------------------------------------------
def _space_kind(space: gym.Space) -> str:
    if isinstance(space, gym.spaces.Discrete):
        return "discrete"
    if isinstance(space, gym.spaces.Box):
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(
                f"action space {space!r} is unbounded: planners sample inside the Box, so give "
                "it finite low and high (e.g. wrap the env in gymnasium.wrappers.ClipAction)"
            )
        return "box"
    raise TypeError(
        f"action space {space!r} is not supported by the planners: use a gymnasium.spaces.Box "
        "or Discrete action space"
    )


def _check_int(value: Any, name: str, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name}={value!r} must be an integer >= {low}")
    return int(value)


def _check_float(value: Any, name: str, low: float, high: float = math.inf) -> float:
    if not isinstance(value, (int, float, np.floating)) or not (low <= float(value) <= high):
        raise ValueError(f"{name}={value!r} must be a number in [{low}, {high}]")
    return float(value)


class Planner(abc.ABC):
    """Base class: receding-horizon optimisation of model-space action sequences.

    :meth:`plan` returns env actions for a batch of latents. The optimised sequence of each row is
    kept (:attr:`solution`) and, with ``warm_start``, shifted by one step (the last step repeated)
    to start the next call. :meth:`reset` forgets it at episode start.

    :param horizon: number of planned steps
    :param seed: seed of the planner's ``torch.Generator``; same seed and inputs → same actions.
        A full :meth:`reset` re-seeds it, so the first action of an episode is a pure function of
        (model, latent, seed). ``None`` draws a random seed.
    :param warm_start: start each call from the previous solution shifted by one step
    """

    def __init__(self, *, horizon: int = 10, seed: int | None = None, warm_start: bool = True):
        self.horizon = _check_int(horizon, "horizon")
        if seed is not None:
            seed = _check_int(seed, "seed", low=0)
        self.seed = seed
        self.warm_start = bool(warm_start)
        self._generator: torch.Generator | None = None
        self._solution: torch.Tensor | None = None
        self._kind: str | None = None

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({args})"

    @property
    def solution(self) -> torch.Tensor | None:
        """The last optimised sequence ``(B, horizon, m)`` in model space (Discrete: probabilities),
        or ``None`` after :meth:`reset`."""
        return self._solution

    def reset(self, mask: Any = None) -> None:
        """Forget the warm start at episode start.

        :param mask: boolean ``(B,)``: forget only these rows (the others keep theirs). ``None``, or
            a mask with every row set, forgets everything and re-seeds the generator.
        """
        if mask is not None:
            m = np.asarray(mask, dtype=bool).reshape(-1)
            if self._solution is not None and not m.all():
                if m.shape[0] != self._solution.shape[0]:
                    raise ValueError(
                        f"reset mask has {m.shape[0]} rows but the planner holds "
                        f"{self._solution.shape[0]}: pass one flag per env"
                    )
                rows = torch.as_tensor(m, device=self._solution.device)
                n = int(rows.sum())
                self._solution[rows] = self._default(n, self._solution.shape[-1], self._kind)
                return
        self._solution = None
        self._generator = None

    def _gen(self, device: torch.device) -> torch.Generator:
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device)
            if self.seed is None:
                self._generator.seed()
            else:
                self._generator.manual_seed(self.seed)
        return self._generator

    def _default(self, rows: int, m: int, kind: str | None, device: Any = None) -> torch.Tensor:
        """The cold-start sequence: zeros (Box) or uniform probabilities (Discrete)."""
        if device is None and self._solution is not None:
            device = self._solution.device
        fill = 1.0 / m if kind == "discrete" else 0.0
        return torch.full((rows, self.horizon, m), fill, device=device)

    def _initial(self, rows: int, m: int, kind: str, device: torch.device) -> torch.Tensor:
        sol = self._solution
        if (
            self.warm_start
            and sol is not None
            and self._kind == kind
            and sol.shape == (rows, self.horizon, m)
            and sol.device == device
        ):
            return torch.cat([sol[:, 1:], sol[:, -1:]], dim=1)
        return self._default(rows, m, kind, device)

    def plan(self, model: WorldModel, z: Any, cost: CostFn, action_space: gym.Space) -> np.ndarray:
        """Plan from latents ``z`` and return the first action of each row's best sequence.

        :param model: world model (``transition``; ILQR also uses ``linearize``)
        :param z: latents ``(B, n)`` (numpy or torch)
        :param cost: callable ``cost(z_seq (B, S, H, n), a_seq (B, S, H, m)) -> (B, S)``, e.g.
            :class:`QuadraticCost`
        :param action_space: the env's action space (Box or Discrete)
        :return: env actions ``(B, *action_space.shape)`` (Discrete: int64 ``(B,)``)
        """
        kind = _space_kind(action_space)
        m = space_action_dim(action_space)
        if model.action_dim != m:
            raise ValueError(
                f"action space {action_space!r} has model-side size {m} but the model was built "
                f"with action_dim={model.action_dim}: plan with the env the model was built for"
            )
        device = model.device
        z = torch.as_tensor(z).to(device=device, dtype=torch.float32)
        if z.dim() != 2 or z.shape[1] != model.latent_dim:
            raise ValueError(
                f"latents of shape {tuple(z.shape)} must be (B, {model.latent_dim}): add a batch "
                "dimension, e.g. z[None]"
            )
        if not torch.isfinite(z).all():
            raise ValueError("latents contain NaN or inf: check the observation and the encoder")
        with torch.no_grad():
            init = self._initial(z.shape[0], m, kind, device)
            seq = self._optimise(model, z, cost, init, kind)
        self._solution, self._kind = seq, kind
        return from_model_action(action_space, seq[:, 0])

    @abc.abstractmethod
    def _optimise(
        self, model: WorldModel, z: torch.Tensor, cost: CostFn, init: torch.Tensor, kind: str
    ) -> torch.Tensor:
        """The optimised sequence ``(B, H, m)`` starting from ``init`` (each planner its own)."""

    # shared by the samplers
    @staticmethod
    def _evaluate(model: WorldModel, z: torch.Tensor, a: torch.Tensor, cost: CostFn):
        """Costs ``(B, S)`` of candidate sequences ``a`` ``(B, S, H, m)`` rolled out from ``z``."""
        B, S, H, m = a.shape
        zt = z.unsqueeze(1).expand(B, S, z.shape[1]).reshape(B * S, -1)
        steps = a.permute(2, 0, 1, 3).reshape(H, B * S, m)  # time-major, contiguous per step
        out = []
        for k in range(H):
            zt = model.transition(zt, steps[k])
            out.append(zt)
        z_seq = torch.stack(out, 0).view(H, B, S, -1).permute(1, 2, 0, 3)
        c = cost(z_seq, a)
        if tuple(c.shape) != (B, S):
            raise ValueError(
                f"cost returned shape {tuple(c.shape)}, expected (B, S) = {(B, S)}: sum over "
                "the horizon and the latent dimensions"
            )
        return c

    @classmethod
    def _around(cls, center, spread, kind: str, samples: int, g: torch.Generator) -> torch.Tensor:
        """``samples`` candidates ``(B, S, H, m)``; candidate 0 is ``center`` (its mode) itself.

        Box: ``center + spread · N(0, 1)`` clipped to [-1, 1] (``spread``: per-step std). Discrete:
        one-hot draws from the per-step probabilities ``spread``.
        """
        if kind == "box":
            B, H, m = center.shape
            eps = torch.randn(B, samples, H, m, generator=g, device=center.device)
            a = (center.unsqueeze(1) + spread.unsqueeze(1) * eps).clamp_(-1.0, 1.0)
            a[:, 0] = center
            return a
        idx = cls._categorical(spread, samples, g)
        idx[:, 0] = center.argmax(-1)
        return nn.functional.one_hot(idx, center.shape[-1]).to(torch.float32)

    @staticmethod
    def _categorical(probs: torch.Tensor, samples: int, g: torch.Generator) -> torch.Tensor:
        """``samples`` index sequences ``(B, S, H)`` from per-step probabilities ``(B, H, K)``."""
        B, H, K = probs.shape
        idx = torch.multinomial(probs.reshape(B * H, K), samples, replacement=True, generator=g)
        return idx.view(B, H, samples).permute(0, 2, 1)


class RandomShooting(Planner):
    """Random shooting (the paper's Stage II): the best of ``num_samples`` uniform sequences.

    Box actions are uniform in the space; Discrete actions uniform categorical sequences.

    :param num_samples: candidate sequences per row
    :param horizon: planned steps
    :param seed: generator seed
    :param warm_start: make the previous best sequence, shifted, one of the candidates, so a
        good plan is kept until a better one is drawn (``False``: the paper's memoryless version)
    """

    def __init__(
        self,
        num_samples: int = 1000,
        *,
        horizon: int = 10,
        seed: int | None = None,
        warm_start: bool = True,
    ) -> None:
        super().__init__(horizon=horizon, seed=seed, warm_start=warm_start)
        self.num_samples = _check_int(num_samples, "num_samples")

    def _optimise(self, model, z, cost, init, kind):
        B, H, m = init.shape
        g = self._gen(z.device)
        S = self.num_samples
        if kind == "box":
            a = torch.rand(B, S, H, m, generator=g, device=z.device) * 2.0 - 1.0
        else:
            uniform = torch.full((B, H, m), 1.0 / m, device=z.device)
            a = nn.functional.one_hot(self._categorical(uniform, S, g), m).to(torch.float32)
        # The shifted previous best (a cold start is a valid Box candidate, not a Discrete one).
        if self.warm_start and (kind == "box" or bool(((init == 0) | (init == 1)).all())):
            a[:, 0] = init
        c = self._evaluate(model, z, a, cost)
        best = c.argmin(1)
        return a[torch.arange(B, device=z.device), best]


class CEM(Planner):
    """Cross-entropy method: refit a sampling distribution to the ``num_elites`` cheapest sequences.

    Box: a Gaussian per step and action dimension in model space, samples clipped to [-1, 1].
    Discrete: a categorical per step, refit to the elites' action frequencies. The current mean
    (mode) is always one of the candidates, so the best cost never gets worse across iterations.

    :param num_samples: candidates per iteration
    :param num_elites: elites the distribution is refit to
    :param iterations: refits per call
    :param momentum: weight of the old distribution in each refit (0: replace, 1: never move)
    :param warm_start: start from the previous mean shifted by one step
    :param horizon: planned steps
    :param seed: generator seed
    :param init_std: initial standard deviation (Box, model space [-1, 1])
    :param min_std: floor of the standard deviation, keeps exploring after convergence
    :param uniform_mix: Discrete only: weight of the uniform distribution mixed into the
        warm-started categorical at each call (the counterpart of restarting the Box std at
        ``init_std``; without it a collapsed distribution never explores again)
    """

    def __init__(
        self,
        num_samples: int = 500,
        num_elites: int = 50,
        iterations: int = 5,
        momentum: float = 0.1,
        warm_start: bool = True,
        *,
        horizon: int = 10,
        seed: int | None = None,
        init_std: float = 1.0,
        min_std: float = 0.05,
        uniform_mix: float = 0.5,
    ) -> None:
        super().__init__(horizon=horizon, seed=seed, warm_start=warm_start)
        self.num_samples = _check_int(num_samples, "num_samples", low=2)
        self.num_elites = _check_int(num_elites, "num_elites")
        if self.num_elites > self.num_samples:
            raise ValueError(
                f"num_elites={num_elites} exceeds num_samples={num_samples}: pick fewer elites"
            )
        self.iterations = _check_int(iterations, "iterations")
        self.momentum = _check_float(momentum, "momentum", 0.0, 1.0)
        self.init_std = _check_float(init_std, "init_std", 1e-6)
        self.min_std = _check_float(min_std, "min_std", 0.0)
        self.uniform_mix = _check_float(uniform_mix, "uniform_mix", 0.0, 1.0)

    def _optimise(self, model, z, cost, init, kind):
        B, H, m = init.shape
        g = self._gen(z.device)
        S, E, mom = self.num_samples, self.num_elites, self.momentum
        mean = init if kind == "box" else (1.0 - self.uniform_mix) * init + self.uniform_mix / m
        std = torch.full_like(mean, self.init_std)
        for _ in range(self.iterations):
            a = self._around(mean, std if kind == "box" else mean, kind, S, g)
            c = self._evaluate(model, z, a, cost)
            top = c.topk(E, dim=1, largest=False).indices
            elites = a.gather(1, top[:, :, None, None].expand(B, E, H, m))
            mean = mom * mean + (1.0 - mom) * elites.mean(1)
            if kind == "box":
                new_std = elites.std(1, unbiased=False)
                std = (mom * std + (1.0 - mom) * new_std).clamp_(min=self.min_std)
        return mean


class MPPI(Planner):
    """Model-predictive path integral control: a cost-weighted average of perturbed sequences.

    Weights are ``softmax(−(c − min c) / temperature)``. Box: Gaussian perturbations of the
    nominal sequence in model space. Discrete: candidates are drawn from the nominal categorical
    mixed with the uniform one (``noise_std`` ∈ [0, 1] is the uniform's weight) and the nominal
    becomes the weighted action frequencies.

    :param num_samples: candidates per iteration
    :param temperature: softmax temperature λ (in cost units)
    :param noise_std: perturbation std in model space (Discrete: uniform mixing weight)
    :param horizon: planned steps
    :param seed: generator seed
    :param iterations: weighted updates per call
    :param warm_start: start from the previous nominal shifted by one step
    """

    def __init__(
        self,
        num_samples: int = 500,
        temperature: float = 0.1,
        noise_std: float = 0.8,
        *,
        horizon: int = 10,
        seed: int | None = None,
        iterations: int = 3,
        warm_start: bool = True,
    ) -> None:
        super().__init__(horizon=horizon, seed=seed, warm_start=warm_start)
        self.num_samples = _check_int(num_samples, "num_samples", low=2)
        self.temperature = _check_float(temperature, "temperature", 1e-12)
        self.noise_std = _check_float(noise_std, "noise_std", 0.0)
        self.iterations = _check_int(iterations, "iterations")

    def _optimise(self, model, z, cost, init, kind):
        B, H, m = init.shape
        g = self._gen(z.device)
        S = self.num_samples
        if kind == "discrete" and self.noise_std > 1.0:
            raise ValueError(
                f"noise_std={self.noise_std} must be in [0, 1] for a Discrete action space (it is "
                "the weight of uniform exploration)"
            )
        nominal = init
        for _ in range(self.iterations):
            if kind == "box":
                spread = torch.full_like(nominal, self.noise_std)
            else:
                spread = (1.0 - self.noise_std) * nominal + self.noise_std / m
            a = self._around(nominal, spread, kind, S, g)
            c = self._evaluate(model, z, a, cost)
            w = torch.softmax(-(c - c.min(1, keepdim=True).values) / self.temperature, dim=1)
            nominal = torch.einsum("bs,bshm->bhm", w, a)
        return nominal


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

    def plan(self, model: WorldModel, z: Any, cost: CostFn, action_space: gym.Space) -> np.ndarray:
        """See :meth:`Planner.plan`; raises ``TypeError`` on a Discrete action space."""
        if isinstance(action_space, gym.spaces.Discrete):
            raise TypeError(
                f"ILQR cannot plan over the Discrete action space {action_space!r}: it needs "
                "continuous actions. Use make_planner('cem'), 'mppi' or 'random' instead"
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


#: Planner classes by :func:`make_planner` name.
PLANNERS: dict[str, type[Planner]] = {
    "random": RandomShooting,
    "cem": CEM,
    "mppi": MPPI,
    "ilqr": ILQR,
}


def make_planner(name: str | Planner, **kwargs: Any) -> Planner:
    """Build a planner by name.

    :param name: ``"random"``, ``"cem"``, ``"mppi"`` or ``"ilqr"`` (case-insensitive), or a
        :class:`Planner` instance, returned as is (then no keyword arguments are allowed)
    :param kwargs: the planner's constructor arguments (``horizon``, ``seed``, ...)
    :return: the planner
    """
    if isinstance(name, Planner):
        if kwargs:
            raise TypeError(
                f"make_planner got a {type(name).__name__} instance and keyword arguments "
                f"{sorted(kwargs)}: configure the instance itself, or pass a planner name"
            )
        return name
    key = name.lower() if isinstance(name, str) else name
    if key not in PLANNERS:
        raise ValueError(f"unknown planner {name!r}: choose one of {sorted(PLANNERS)}")
    try:
        return PLANNERS[key](**kwargs)
    except TypeError as err:
        raise TypeError(f"make_planner({name!r}, ...): {err}") from err
