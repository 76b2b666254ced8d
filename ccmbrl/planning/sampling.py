"""Sampling planners: random shooting, CEM / iCEM and MPPI, batched over candidates.

Each is an optimiser against a cost function of candidate sequences (``cost_fn(a) -> (B, S)``,
see :meth:`~ccmbrl.planning.Planner.optimize`): it draws candidates inside the model-side action
space, scores them with the cost function and refits; it never sees the model.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from ccmbrl.planning.base import CostFn, Planner, _check_float, _check_int, register_planner
from ccmbrl.planning.model_env import LocalDynamics, ModelActionSpace

__all__ = ["CEM", "ICEM", "MPPI", "RandomShooting"]


@register_planner("random")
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
        self.check_size()

    def _optimise(
        self,
        cost_fn: CostFn,
        init: torch.Tensor,
        actions: ModelActionSpace,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor:
        B, H, m = init.shape
        device = init.device
        g = self._gen(device)
        S = self.num_samples
        if not actions.discrete:
            width = actions.high - actions.low
            a = torch.rand(B, S, H, m, generator=g, device=device) * width + actions.low
        else:
            uniform = torch.full((B, H, m), 1.0 / m, device=device)
            a = nn.functional.one_hot(self._categorical(uniform, S, g), m).to(torch.float32)
        # The shifted previous best (a cold start is a valid Box candidate, not a Discrete one).
        if self.warm_start and (not actions.discrete or bool(((init == 0) | (init == 1)).all())):
            a[:, 0] = init
        c = cost_fn(a)
        best = c.argmin(1)
        return a[torch.arange(B, device=device), best]


@register_planner("cem")
class CEM(Planner):
    """Cross-entropy method: refit a sampling distribution to the ``num_elites`` cheapest sequences.

    Box: a Gaussian per step and action dimension in model space, samples clipped to [-1, 1].
    Discrete: a categorical per step, refit to the elites' action frequencies. The current mean
    (mode) is always one of the candidates.

    With the defaults this is the classic CEM (white noise, returns the final mean). The iCEM
    options (Pinneri et al. 2020; :class:`ICEM` sets them) make it robust at long horizons, where
    white-noise CEM fails: on the true pendulum at horizon 30 the classic version averages
    elites that swing left and right into a mean that does neither (measured: docs/planners.md).

    :param num_samples: candidates of the first iteration
    :param num_elites: elites the distribution is refit to
    :param iterations: refits per call
    :param momentum: weight of the old distribution in each refit (0: replace, 1: never move)
    :param warm_start: start from the previous solution shifted by one step
    :param horizon: planned steps
    :param seed: generator seed
    :param init_std: initial standard deviation (Box, model space [-1, 1])
    :param min_std: floor of the standard deviation, keeps exploring after convergence
    :param uniform_mix: Discrete only: weight of the uniform distribution mixed into the
        warm-started categorical at each call (the counterpart of restarting the Box std at
        ``init_std``; without it a collapsed distribution never explores again)
    :param noise_beta: Box only: spectral exponent of the sampling noise along time (0: white;
        iCEM uses 2–2.5: smooth sequences)
    :param keep_elites: fraction of each iteration's elites carried into the next iteration's
        candidates (and, shifted by one step, into the next call's first iteration)
    :param population_decay: the candidates of iteration ``i`` are
        ``max(num_samples · decay^-i, 2 · num_elites)``
    :param return_best: return the cheapest sequence seen in any iteration instead of the mean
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
        noise_beta: float = 0.0,
        keep_elites: float = 0.0,
        population_decay: float = 1.0,
        return_best: bool = False,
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
        self.noise_beta = _check_float(noise_beta, "noise_beta", 0.0, 10.0)
        self.keep_elites = _check_float(keep_elites, "keep_elites", 0.0, 1.0)
        self.population_decay = _check_float(population_decay, "population_decay", 1.0)
        self.return_best = bool(return_best)
        self._elites: torch.Tensor | None = None
        self.check_size()

    def _forget(self) -> None:
        self._elites = None

    def _carried(self, B: int, H: int, m: int, device: torch.device) -> torch.Tensor | None:
        """The previous call's kept elites shifted by one step, when they fit this call."""
        prev = self._elites
        if not self.warm_start or prev is None or prev.shape[0] != B or prev.shape[2:] != (H, m):
            return None
        if prev.device != device:
            return None
        return torch.cat([prev[:, :, 1:], prev[:, :, -1:]], 2)

    def _optimise(
        self,
        cost_fn: CostFn,
        init: torch.Tensor,
        actions: ModelActionSpace,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor:
        B, H, m = init.shape
        device, box = init.device, not actions.discrete
        g = self._gen(device)
        E, mom = self.num_elites, self.momentum
        n_keep = int(round(self.keep_elites * E))
        mean = init if box else (1.0 - self.uniform_mix) * init + self.uniform_mix / m
        std = torch.full_like(mean, self.init_std)
        kept = self._carried(B, H, m, device) if n_keep else None
        rows = torch.arange(B, device=device)
        best_a, best_c = mean.clone(), torch.full((B,), math.inf, device=device)
        for i in range(self.iterations):
            S = max(int(self.num_samples * self.population_decay**-i), 2 * E)
            a = self._around(mean, std if box else mean, actions, S, g, self.noise_beta)
            if kept is not None:
                a = torch.cat([a, kept], 1)
            c = cost_fn(a)
            cmin, imin = c.min(1)
            better = cmin < best_c
            best_c = torch.where(better, cmin, best_c)
            best_a = torch.where(better[:, None, None], a[rows, imin], best_a)
            top = c.topk(E, dim=1, largest=False).indices
            elites = a.gather(1, top[:, :, None, None].expand(B, E, H, m))
            mean = mom * mean + (1.0 - mom) * elites.mean(1)
            if box:
                new_std = elites.std(1, unbiased=False)
                std = (mom * std + (1.0 - mom) * new_std).clamp_(min=self.min_std)
            kept = elites[:, :n_keep] if n_keep else None  # topk is sorted: the best ones
        self._elites = kept
        if not self.return_best:
            return mean
        return best_a


@register_planner("icem")
class ICEM(CEM):
    """iCEM (Pinneri et al. 2020): CEM with smooth coloured-noise samples, elites kept between
    iterations and shifted between steps, a shrinking population, and the best sequence returned.

    Arguments are :class:`CEM`'s; only the defaults differ (:attr:`DEFAULTS`, the ones measured
    best on the pendulum swing-up, docs/planners.md).
    """

    #: The arguments in which iCEM's defaults differ from :class:`CEM`'s.
    DEFAULTS = {
        # 300 × 3 reaches the swing-up time-in-goal of 500 × 5 on the oracle (0.642 vs 0.644),
        # the state MLP (0.642 both) and FrameAE (0.54/0.64 vs 0.52/0.64) at 45% of the rollouts
        "num_samples": 300,
        "iterations": 3,
        "init_std": 0.5,
        "noise_beta": 2.0,
        "keep_elites": 0.3,
        "population_decay": 1.25,
        "return_best": True,
    }

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **{**self.DEFAULTS, **kwargs})


@register_planner("mppi")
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
    :param noise_beta: Box only: spectral exponent of the perturbations along time (0: white,
        2: smooth; see :func:`~ccmbrl.planning.colored_noise`)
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
        noise_beta: float = 0.0,
    ) -> None:
        super().__init__(horizon=horizon, seed=seed, warm_start=warm_start)
        self.num_samples = _check_int(num_samples, "num_samples", low=2)
        self.temperature = _check_float(temperature, "temperature", 1e-12)
        self.noise_std = _check_float(noise_std, "noise_std", 0.0)
        self.iterations = _check_int(iterations, "iterations")
        self.noise_beta = _check_float(noise_beta, "noise_beta", 0.0, 10.0)
        self.check_size()

    def _optimise(
        self,
        cost_fn: CostFn,
        init: torch.Tensor,
        actions: ModelActionSpace,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor:
        B, H, m = init.shape
        g = self._gen(init.device)
        S = self.num_samples
        if actions.discrete and self.noise_std > 1.0:
            raise ValueError(
                f"noise_std={self.noise_std} must be in [0, 1] for a Discrete action space (it is "
                "the weight of uniform exploration)"
            )
        nominal = init
        for _ in range(self.iterations):
            if not actions.discrete:
                spread = torch.full_like(nominal, self.noise_std)
            else:
                spread = (1.0 - self.noise_std) * nominal + self.noise_std / m
            a = self._around(nominal, spread, actions, S, g, self.noise_beta)
            c = cost_fn(a)
            w = torch.softmax(-(c - c.min(1, keepdim=True).values) / self.temperature, dim=1)
            nominal = torch.einsum("bs,bshm->bhm", w, a)
        return nominal
