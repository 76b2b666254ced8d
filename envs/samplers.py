"""State samplers: true states drawn uniformly from a per-env box, for ``sampler="uniform"``.

A sampler is ``fn(rng: np.random.Generator, n: int) -> np.ndarray`` of shape ``(n, d)`` (float64).
Each env's sampler is a field of its record (``EnvRecord.state_sampler``);
:func:`register_state_sampler` and :func:`get_state_sampler` are the front doors onto it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ccmbrl.envs.record import _RECORDS, EnvRecord, StateSampler

__all__ = ["StateSampler", "box_sampler", "get_state_sampler", "register_state_sampler"]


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
    """Register (or replace) the state sampler of a base env id: the ``state_sampler`` of its
    record (a record is made for an env that has none yet).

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
    old = _RECORDS.get(base_id)
    # only the sampler changes: the record's pixel id is registered with Gymnasium already
    _RECORDS[base_id] = (
        EnvRecord(base_id, state_sampler=fn)
        if old is None
        else dataclasses.replace(old, state_sampler=fn)
    )


def get_state_sampler(base_id: str) -> StateSampler:
    """The state sampler of a base env id (its record's ``state_sampler``).

    :param base_id: Gymnasium id of the base env, e.g. ``"Pendulum-v1"``
    :return: ``fn(rng, n) -> (n, d)`` float64 states
    """
    record = _RECORDS.get(base_id) if isinstance(base_id, str) else None
    if record is None or record.state_sampler is None:
        known = sorted(k for k, r in _RECORDS.items() if r.state_sampler is not None)
        raise ValueError(
            f"no state sampler is known for {base_id!r} (known: {known}): register one "
            f"with ccmbrl.envs.register_state_sampler({base_id!r}, box_sampler(low, high)), or "
            "collect with sampler='rollout'"
        )
    return record.state_sampler
