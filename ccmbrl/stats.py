"""Statistics of sweeps: interquartile mean (IQM), bootstrap intervals, probability of improvement.

These follow rliable (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice", 2021):
IQM as the aggregate, percentile bootstrap confidence intervals, and the probability of
improvement instead of a t-interval over a handful of seeds. They are implemented here in numpy
rather than imported because rliable 1.2.0 (the newest) cannot be used with this project's pinned
stack: it caps ``arch < 8``, and arch 7.2.0 fails at import with pandas 3.1
(``deprecate_kwarg() missing 1 required positional argument``); it would also bring pandas,
statsmodels and seaborn back into a demo install that otherwise needs none of them (and SciPy,
needed before for one ``t.ppf``).

The data of a sweep are nested: each seed (an independent training run) is evaluated from a few
start states (episodes), and the start states depend on the seed. Every β is evaluated on the
same (seed, start) pairs, so comparisons with β = 0 are paired. The bootstrap is two-level: draw
seeds with replacement, then start states with replacement within each drawn seed (with one seed
only the start states are resampled, so a one-seed demo still gets an interval, over start
states). Every β is resampled with the same indices.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = [
    "bootstrap_paired",
    "improvement_per_row",
    "iqm",
    "iqm_ci",
    "iqm_per_row",
    "probability_of_improvement",
]

#: Bootstrap resamples (rliable uses 2,000 for its figures' CIs as well).
REPS = 2000


def iqm(values: Any, axis: int | None = None) -> Any:
    """Interquartile mean: the mean of the middle 50 % (``scipy.stats.trim_mean(x, 0.25)``).

    ``int(0.25·n)`` values are cut from each end, as SciPy and rliable do (so for ``n < 4`` it is
    the plain mean). ``nan`` values are dropped when ``axis`` is ``None``.

    :param values: samples (any shape)
    :param axis: axis to aggregate over (``None``: all values)
    :return: the IQM (a float, or an array when ``axis`` is given); ``nan`` when empty
    """
    x = np.asarray(values, dtype=np.float64)
    if axis is None:
        x = x[np.isfinite(x)].reshape(-1)
        axis = 0
    n = x.shape[axis]
    if n == 0:
        return math.nan
    cut = int(0.25 * n)
    x = np.sort(x, axis=axis)
    x = np.take(x, np.arange(cut, n - cut), axis=axis)
    out = x.mean(axis=axis)
    return float(out) if np.ndim(out) == 0 else out


def _percentile_ci(samples: np.ndarray, level: float) -> tuple[float, float]:
    samples = samples[np.isfinite(samples)]
    if samples.size == 0:
        return math.nan, math.nan
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def iqm_ci(
    values: Sequence[float], level: float = 0.95, reps: int = REPS, seed: int = 0
) -> tuple[float, float, float]:
    """IQM of independent samples (e.g. one value per seed) and its percentile bootstrap CI.

    :param values: samples (``None`` and non-finite values are dropped)
    :param level: confidence level
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: ``(iqm, low, high)``; ``low`` and ``high`` are ``nan`` for fewer than 2 samples
    """
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    point = iqm(x)
    if x.size < 2:
        return point, math.nan, math.nan
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(int(reps), x.size))
    lo, hi = _percentile_ci(iqm(x[idx], axis=1), level)
    return point, lo, hi


def iqm_per_row(x: np.ndarray) -> np.ndarray:
    """IQM of each row's values: ``x`` of shape ``(R, ...)`` → ``(R,)`` (for bootstrap statistics).

    :param x: array whose first axis indexes resamples
    :return: one IQM per row
    """
    x = np.asarray(x, dtype=np.float64)
    return np.asarray(iqm(x.reshape(x.shape[0], -1), axis=1), dtype=np.float64).reshape(-1)


def probability_of_improvement(cost: Any, cost_ref: Any) -> float:
    """P(cost < reference cost) over paired episodes, ties counted ½ (lower cost is better).

    rliable's probability of improvement compares all pairs of runs of a task; here every episode
    has its own reference (the same seed and start state under β = 0), so the pairs are these.
    Non-finite pairs are left out.

    :param cost: episode costs, any shape
    :param cost_ref: the paired reference costs, same shape
    :return: a probability in [0, 1] (``nan`` when there are no finite pairs)
    """
    a, b = np.asarray(cost, dtype=np.float64), np.asarray(cost_ref, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return math.nan
    return float(np.mean((a[ok] < b[ok]) + 0.5 * (a[ok] == b[ok])))


def improvement_per_row(cost: np.ndarray, cost_ref: np.ndarray) -> np.ndarray:
    """:func:`probability_of_improvement` of each row: ``(R, ...)`` arrays → ``(R,)``.

    :param cost: episode costs, first axis the resamples
    :param cost_ref: the paired reference costs, same shape
    :return: one probability per row
    """
    a = np.asarray(cost, dtype=np.float64).reshape(len(cost), -1)
    b = np.asarray(cost_ref, dtype=np.float64).reshape(len(cost_ref), -1)
    return ((a < b) + 0.5 * (a == b)).mean(axis=1)


def bootstrap_paired(
    matrices: dict[Any, np.ndarray],
    statistic: Callable[[dict[Any, np.ndarray]], dict[str, np.ndarray]],
    level: float = 0.95,
    reps: int = REPS,
    seed: int = 0,
) -> dict[str, tuple[float, float, float]]:
    """Point estimates and two-level paired percentile bootstrap CIs of statistics of episodes.

    Each matrix is ``(n_seeds, n_starts)``: row ``i`` the episodes of seed ``i`` from its start
    states, the same (seed, start) pairs in every matrix. A resample draws seeds with replacement
    and, within each drawn seed, start states with replacement; every matrix gets the same
    indices, so paired differences stay paired. Values should be finite.

    :param matrices: episode values by key (e.g. by β), all of one shape
    :param statistic: vectorised: ``statistic({key: array (R, n_seeds, n_starts)})`` →
        ``{name: array (R,)}`` (e.g. with :func:`iqm_per_row`); called once on the data
        (``R = 1``) and once on all resamples (``R = reps``)
    :param level: confidence level
    :param reps: bootstrap resamples
    :param seed: seed of the resampling
    :return: ``{name: (estimate, low, high)}``; the interval is ``nan`` when there is a single
        episode
    """
    mats = {k: np.asarray(v, dtype=np.float64) for k, v in matrices.items()}
    shapes = {m.shape for m in mats.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ValueError(
            f"bootstrap_paired needs (n_seeds, n_starts) matrices of one shape, got {shapes}: "
            "evaluate every β on the same seeds and start states"
        )
    n_seeds, n_starts = next(iter(shapes))
    point = {k: float(np.asarray(v).reshape(-1)[0])
             for k, v in statistic({k: m[None] for k, m in mats.items()}).items()}  # fmt: skip
    if n_seeds * n_starts < 2:
        return {k: (v, math.nan, math.nan) for k, v in point.items()}
    rng = np.random.default_rng(seed)
    reps = int(reps)
    rows = rng.integers(0, n_seeds, size=(reps, n_seeds, 1))
    cols = rng.integers(0, n_starts, size=(reps, n_seeds, n_starts))
    samples = statistic({k: m[rows, cols] for k, m in mats.items()})
    out = {}
    for k, v in point.items():
        lo, hi = _percentile_ci(np.asarray(samples[k], dtype=np.float64).reshape(-1), level)
        out[k] = (v, lo, hi)
    return out
