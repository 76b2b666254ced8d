"""The optimiser interface: a planner optimises sequences of model-space actions.

A :class:`Planner` is a pure optimiser (mbrl-lib's ``Optimizer``): :meth:`Planner.optimize`
minimises a cost function of ``(B, S, horizon, m)`` candidate sequences inside a
:class:`~ccmbrl.planning.model_env.ModelActionSpace` (the box [-1, 1]^m, or one-hot choices) and
keeps the result as its warm start. It never sees the model, the env or its action space: the
rollout, the objective and the action conversion belong to the
:class:`~ccmbrl.planning.model_env.LatentModelEnv`, the receding-horizon loop to the
:class:`~ccmbrl.planning.mpc.MPCController`. Candidates are batched tensors: the only Python
loops are over the horizon and the optimiser's iterations.
"""

from __future__ import annotations

import abc
import math
import os
from collections.abc import Callable
from functools import lru_cache
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ccmbrl.planning.horizon import DEFAULT_HORIZON
from ccmbrl.planning.model_env import (
    CostFn,
    LatentDynamics,
    LatentModelEnv,
    LocalDynamics,
    ModelActionSpace,
)

__all__ = [
    "PLANNERS",
    "CostFn",
    "LatentDynamics",
    "Planner",
    "colored_noise",
    "make_planner",
    "register_planner",
]


@lru_cache(maxsize=64)
def _noise_basis(beta: float, horizon: int) -> torch.Tensor:
    """``(horizon, 2K)`` map from unit Gaussians to unit-variance 1/f^β noise (see below)."""
    freqs = torch.fft.rfftfreq(horizon, dtype=torch.float64)
    freqs[0] = freqs[1] if horizon > 1 else 1.0  # the DC term gets the lowest frequency's power
    scale = freqs ** (-beta / 2.0)
    k = freqs.shape[0]
    # One column per real and per imaginary Fourier coefficient: x = irfft(scale · (u + i v)).
    eye = torch.eye(k, dtype=torch.float64)
    basis = torch.cat(
        [
            torch.fft.irfft(scale * eye, n=horizon),
            torch.fft.irfft(1j * scale * eye, n=horizon),
        ]
    ).T
    std = basis.pow(2).sum(1).mean().sqrt()
    return (basis / std).to(torch.float32)


def colored_noise(
    beta: float, batch: tuple[int, ...], horizon: int, g: torch.Generator, device: Any = None
) -> torch.Tensor:
    """Gaussian noise ``(*batch, horizon)`` with power spectrum ∝ 1/f^β along the last axis.

    β = 0 is white noise; β ≈ 2 gives smooth, low-frequency sequences (iCEM, Pinneri et al.
    2020), which a planner needs to find coherent pushes over long horizons. Unit variance.

    :param beta: spectral exponent β ≥ 0
    :param batch: leading shape
    :param horizon: sequence length
    :param g: generator
    :param device: device of the result
    :return: the noise
    """
    if beta == 0.0 or horizon < 2:
        return torch.randn(*batch, horizon, generator=g, device=device)
    basis = _noise_basis(float(beta), int(horizon)).to(device)
    u = torch.randn(*batch, basis.shape[1], generator=g, device=device)
    return u @ basis.T


def _check_int(value: Any, name: str, low: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        hint = f" (write {int(value)}, not {value!r})" if _integral_float(value) else ""
        raise ValueError(f"{name}={value!r} must be an integer >= {low}{hint}")
    return int(value)


def _integral_float(value: Any) -> bool:
    return isinstance(value, (float, np.floating)) and math.isfinite(value) and value == int(value)


def _check_float(value: Any, name: str, low: float, high: float = math.inf) -> float:
    if not isinstance(value, (int, float, np.floating)) or not (low <= float(value) <= high):
        raise ValueError(f"{name}={value!r} must be a number in [{low}, {high}]")
    return float(value)


#: The largest share of the machine's physical memory one planning call may take.
MEMORY_FRACTION = 0.5

#: float32 working copies per candidate step and dimension a sampling planner holds at its peak
#: (measured: random shooting, CEM and MPPI peak at about 4 per latent and 6 per action
#: dimension: candidates, noise, the rolled-out latents, their stack and the cost's terms;
#: 8 per action leaves a margin).
_COPIES_PER_LATENT, _COPIES_PER_ACTION = 4, 8


@lru_cache(maxsize=1)
def physical_memory() -> int | None:
    """This machine's physical memory in bytes, or ``None`` where the OS does not say.

    :return: bytes
    """
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def _gb(n_bytes: float) -> str:
    return f"{n_bytes / 2**30:.3g} GB"


class Planner(abc.ABC):
    """Base class of the optimisers: receding-horizon optimisation of model-space sequences.

    :meth:`optimize` minimises a cost function of candidate action sequences and returns each
    row's optimised sequence. The warm start lives here, where it is cheapest (no copy leaves
    the optimiser): the sequence of each row is kept (:attr:`solution`) and, with
    ``warm_start``, shifted by one step (the last step repeated) to start the next call, along
    with any optimiser-specific memory (iCEM's kept elites). :meth:`reset` forgets it at episode
    start.

    Subclasses implement :meth:`_optimise`. An optimiser that needs derivatives of the model
    (iLQR) sets :attr:`needs_dynamics` and is also given a
    :class:`~ccmbrl.planning.model_env.LocalDynamics`; the samplers use the cost function alone.

    :param horizon: number of planned steps
    :param seed: seed of the planner's ``torch.Generator``; same seed and inputs → same actions.
        A full :meth:`reset` re-seeds it, so the first action of an episode is a pure function of
        (model, latent, seed). ``None`` draws a random seed.
    :param warm_start: start each call from the previous solution shifted by one step
    """

    #: Whether :meth:`optimize` needs ``dynamics`` (the model's derivatives), not only the cost.
    needs_dynamics: bool = False

    def __init__(
        self, *, horizon: int = DEFAULT_HORIZON, seed: int | None = None, warm_start: bool = True
    ):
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

    # -- the size guard, shared by every planner (their constructors and each planning call) ---
    def _candidates(self) -> int:
        """Candidate sequences rolled out together per batch row (samplers: ``num_samples``)."""
        return int(getattr(self, "num_samples", 1))

    def plan_bytes(self, rows: int, latent_dim: int, action_dim: int) -> tuple[int, str]:
        """The memory one planning call takes at its peak, estimated, and how it is made up.

        Samplers hold ``rows × num_samples × horizon`` candidate steps of float32 working
        copies (:data:`_COPIES_PER_LATENT` per latent and :data:`_COPIES_PER_ACTION` per action
        dimension); coloured noise (``noise_beta > 0``) adds a ``horizon × horizon`` float64
        basis. Planners with other working sets (iLQR) override this.

        :param rows: batch rows planned together
        :param latent_dim: ``n``
        :param action_dim: model-side action size ``m``
        :return: ``(bytes, a formula naming the factors)``
        """
        H, S = self.horizon, self._candidates()
        per_step = _COPIES_PER_LATENT * latent_dim + _COPIES_PER_ACTION * action_dim
        total = 4 * rows * S * H * per_step
        formula = (
            f"{rows} rows × num_samples={S} × horizon={H} × ({_COPIES_PER_LATENT}·latent "
            f"{latent_dim} + {_COPIES_PER_ACTION}·action {action_dim}) working copies × 4 bytes"
        )
        if float(getattr(self, "noise_beta", 0.0)) > 0.0 and H > 1:
            total += 32 * H * (H + 2)  # _noise_basis: float64 and float32 copies, FFT scratch
            formula += f" + coloured-noise basis horizon² × 32 bytes = {_gb(32 * H * (H + 2))}"
        return total, formula

    def check_size(self, rows: int = 1, latent_dim: int = 1, action_dim: int = 1) -> None:
        """Refuse a plan that would take more than :data:`MEMORY_FRACTION` of the machine's
        memory, before allocating any of it (the constructors check the smallest problem, the
        controller the real one before each call).

        :param rows: batch rows planned together
        :param latent_dim: ``n``
        :param action_dim: model-side action size ``m``
        """
        limit = physical_memory()
        if limit is None:
            return
        total, limit = limit, int(limit * MEMORY_FRACTION)
        need, formula = self.plan_bytes(rows, latent_dim, action_dim)
        if need > limit:
            size = f"horizon={self.horizon}"
            if hasattr(self, "num_samples"):
                size += f", num_samples={self._candidates()}"
            raise ValueError(
                f"{type(self).__name__}({size}) would need about {_gb(need)} per plan call "
                f"({formula}), more than {_gb(limit)} ({MEMORY_FRACTION:.0%} of this machine's "
                f"{_gb(total)}): lower "
                "horizon (e.g. the task's default, 10 to 30 steps) or num_samples (hundreds)"
            )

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
                self._forget()
                rows = torch.as_tensor(m, device=self._solution.device)
                n = int(rows.sum())
                self._solution[rows] = self._default(n, self._solution.shape[-1], self._kind)
                return
        self._solution = None
        self._generator = None
        self._forget()

    def _forget(self) -> None:
        """Drop any per-episode state other than the solution (subclasses with memory)."""
        return None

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

    # -- the optimiser --------------------------------------------------------------------------
    def optimize(
        self,
        cost_fn: CostFn,
        actions: ModelActionSpace,
        rows: int = 1,
        *,
        device: torch.device | str | None = None,
        dynamics: LocalDynamics | None = None,
    ) -> torch.Tensor:
        """Minimise ``cost_fn`` over ``rows`` sequences of ``horizon`` actions in ``actions``.

        Starts from the warm start (the previous solution shifted by one step) or cold, and keeps
        the result as :attr:`solution`.

        :param cost_fn: ``cost_fn(a (rows, S, horizon, m)) -> (rows, S)`` costs, lower is
            better, e.g. ``LatentModelEnv.at(z0)``
        :param actions: the model-side action space searched (``ModelActionSpace.of(space)``)
        :param rows: independent problems solved together (batch rows)
        :param device: device of the candidates (the model's)
        :param dynamics: the model's derivatives at the same start latents
            (``LatentModelEnv.at(z0)``); required by optimisers with :attr:`needs_dynamics`
            (iLQR), ignored by the others
        :return: the optimised sequences ``(rows, horizon, m)`` (Discrete: probabilities)
        """
        rows = _check_int(rows, "rows")
        device = torch.device("cpu") if device is None else torch.device(device)
        with torch.no_grad():
            init = self._initial(rows, actions.dim, actions.kind, device)
            seq = self._optimise(cost_fn, init, actions, dynamics)
        self._solution, self._kind = seq, actions.kind
        return seq

    @abc.abstractmethod
    def _optimise(
        self,
        cost_fn: CostFn,
        init: torch.Tensor,
        actions: ModelActionSpace,
        dynamics: LocalDynamics | None,
    ) -> torch.Tensor:
        """The optimised sequences ``(B, H, m)`` starting from ``init`` (each planner its own)."""

    # -- the pre-issue-19 entry point -----------------------------------------------------------
    def plan(self, model: LatentDynamics, z: Any, cost: Any, action_space: gym.Space) -> np.ndarray:
        """One MPC step in one call: the first env action of each row's optimised sequence.

        A thin wrapper of :class:`~ccmbrl.planning.MPCController` (``MPCController(model, self,
        action_space, objective=cost).plan(z)``); a controller kept across steps is the same
        thing without rebuilding the model-env each call.

        :param model: the dynamics (:class:`LatentDynamics`), e.g. any world model
        :param z: latents ``(B, n)`` (numpy or torch)
        :param cost: ``cost(z_seq (B, S, H, n), a_seq (B, S, H, m)) -> (B, S)``, e.g.
            :class:`QuadraticCost`
        :param action_space: the env's action space (Box or Discrete)
        :return: env actions ``(B, *action_space.shape)`` (Discrete: int64 ``(B,)``)
        """
        from ccmbrl.planning.mpc import MPCController

        return MPCController(model, self, action_space, objective=cost).plan(z)

    @staticmethod
    def _evaluate(model: LatentDynamics, z: torch.Tensor, a: torch.Tensor, cost: CostFn):
        """Costs ``(B, S)`` of model-space sequences ``a`` ``(B, S, H, m)`` rolled out from ``z``
        (:meth:`LatentModelEnv.evaluate`, for callers that hold no model-env)."""
        space = gym.spaces.Box(-1.0, 1.0, (int(model.action_dim),), np.float32)
        return LatentModelEnv(model, space, cost).evaluate(z, a)

    # shared by the samplers
    @classmethod
    def _around(
        cls,
        center: torch.Tensor,
        spread: torch.Tensor,
        actions: ModelActionSpace,
        samples: int,
        g: torch.Generator,
        noise_beta: float = 0.0,
    ) -> torch.Tensor:
        """``samples`` candidates ``(B, S, H, m)``; candidate 0 is ``center`` (its mode) itself.

        Box: ``center + spread · ε`` clipped to the box (``spread``: per-step std), ``ε`` unit
        Gaussian noise, white or coloured along time (:func:`colored_noise`, exponent
        ``noise_beta``). Discrete: one-hot draws from the per-step probabilities ``spread``.
        """
        if not actions.discrete:
            B, H, m = center.shape
            eps = colored_noise(noise_beta, (B, samples, m), H, g, center.device)
            eps = eps.transpose(-1, -2)  # (B, S, H, m)
            a = (center.unsqueeze(1) + spread.unsqueeze(1) * eps).clamp_(actions.low, actions.high)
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


#: Planner classes by :func:`make_planner` name (filled by :func:`register_planner`).
PLANNERS: dict[str, type[Planner]] = {}

_P = TypeVar("_P", bound=type)


def register_planner(name: str) -> Callable[[_P], _P]:
    """Class decorator: make a :class:`Planner` subclass buildable as ``make_planner(name)``.

    :param name: lower-case registry name
    :return: the decorator (returns the class unchanged)
    """

    def decorate(cls: _P) -> _P:
        if not (isinstance(cls, type) and issubclass(cls, Planner)):
            raise TypeError(f"{cls!r} is not a Planner subclass: only planners can be registered")
        key = name.lower()
        if key in PLANNERS and PLANNERS[key] is not cls:
            raise ValueError(f"a different planner is registered as {key!r}: pick another name")
        PLANNERS[key] = cls
        return cls

    return decorate


def make_planner(name: str | Planner, **kwargs: Any) -> Planner:
    """Build a planner by name.

    :param name: a key of :data:`PLANNERS` (``"random"``, ``"cem"``, ``"icem"``, ``"mppi"``,
        ``"ilqr"``, case-insensitive), or a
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
