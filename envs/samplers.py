"""State samplers: true states drawn uniformly from a per-env box, for ``sampler="uniform"``.

A sampler is ``fn(rng: np.random.Generator, n: int) -> np.ndarray`` of shape ``(n, d)`` (float64),
keyed by the Gymnasium base id. Register your own with :func:`register_state_sampler`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

StateSampler = Callable[[np.random.Generator, int], np.ndarray]

_SAMPLERS: dict[str, StateSampler] = {}


def box_sampler(low: Sequence[float], high: Sequence[float]) -> StateSampler:
    """A sampler drawing each state coordinate uniformly from ``[low_i, high_i]``.

    :param low: lower corner of the box, one value per state coordinate
    :param high: upper corner of the box
    :return: ``fn(rng, n) -> (n, d)`` float64 states
    """
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(hi < lo):
        raise ValueError(
            f"box low={low!r}, high={high!r} must be 1-D of equal length with low <= high"
        )

    def sample(rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(lo, hi, size=(int(n), len(lo)))

    sample.low, sample.high = lo, hi  # type: ignore[attr-defined]  (documents the box)
    return sample


def register_state_sampler(base_id: str, fn: StateSampler) -> None:
    """Register (or replace) the state sampler of a base env id.

    :param base_id: Gymnasium id of the base env, e.g. ``"Pendulum-v1"``
    :param fn: ``fn(rng: np.random.Generator, n: int) -> (n, d)`` array of true states
    """
    if not isinstance(base_id, str):
        raise TypeError(f"base_id={base_id!r} must be a str Gymnasium id like 'Pendulum-v1'")
    if not callable(fn):
        raise TypeError(
            f"state sampler {fn!r} is not callable: pass fn(rng, n) -> (n, d) states, e.g. "
            "ccmbrl.envs.box_sampler(low, high)"
        )
    _SAMPLERS[base_id] = fn


def get_state_sampler(base_id: str) -> StateSampler:
    """The state sampler registered for a base env id.

    :param base_id: Gymnasium id of the base env, e.g. ``"Pendulum-v1"``
    :return: ``fn(rng, n) -> (n, d)`` float64 states
    """
    if base_id not in _SAMPLERS:
        raise ValueError(
            f"no state sampler is known for {base_id!r} (known: {sorted(_SAMPLERS)}): register one "
            f"with ccmbrl.envs.register_state_sampler({base_id!r}, box_sampler(low, high)), or "
            "collect with sampler='rollout'"
        )
    return _SAMPLERS[base_id]


# Boxes over the states each env's dynamics visit. Pendulum: θ ∈ [−π, π], θ̇ ∈ [−8, 8] (its
# speed limit). CartPole: inside its termination bounds (|x| ≤ 2.4, |θ| ≤ 12°) with the speeds a
# random policy reaches. Acrobot and MountainCar: their full observation boxes.
register_state_sampler("Pendulum-v1", box_sampler([-np.pi, -8.0], [np.pi, 8.0]))
register_state_sampler(
    "CartPole-v1", box_sampler([-2.4, -2.0, -0.2095, -2.5], [2.4, 2.0, 0.2095, 2.5])
)
register_state_sampler(
    "Acrobot-v1",
    box_sampler([-np.pi, -np.pi, -4 * np.pi, -9 * np.pi], [np.pi, np.pi, 4 * np.pi, 9 * np.pi]),
)
register_state_sampler("MountainCar-v0", box_sampler([-1.2, -0.07], [0.6, 0.07]))
register_state_sampler("MountainCarContinuous-v0", box_sampler([-1.2, -0.07], [0.6, 0.07]))
