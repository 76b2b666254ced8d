"""Step a base env from given true states: ``step_states(base, states, actions)``.

The generic path sets ``base.state`` and calls the base env's own ``step`` for every row, so the
transition is exactly the env's. Envs whose step is cheap to vectorise get a batched twin that
repeats the same floating-point operations in the same order and dtypes (it reads ``g``, ``dt``,
limits, … from the env instance), checked bit-for-bit against the env's own ``step`` in
tests/test_envs.py. The twin is used only for the exact class it was written for.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium.envs.classic_control.pendulum import PendulumEnv, angle_normalize

BatchedStep = Callable[[Any, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]


def _scalar_square(a: np.ndarray) -> np.ndarray:
    """``x ** 2`` as NumPy scalars compute it (``pow``), which can differ from the array ``x * x``
    by an ulp: element by element, so rewards match the scalar ``step`` bit for bit."""
    if a.dtype == np.float64:
        return np.array([v**2 for v in a.tolist()], dtype=np.float64)  # float ** 2 is C pow()
    return np.array([v**2 for v in a], dtype=a.dtype)


def _pendulum_step(
    env: PendulumEnv, states: np.ndarray, actions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Same expressions as PendulumEnv.step; u stays float32 as in the scalar code (NEP 50).
    th, thdot = states[:, 0], states[:, 1]
    g, m, l, dt = env.g, env.m, env.l, env.dt  # noqa: E741  (Gymnasium's names)
    u = np.clip(actions, -env.max_torque, env.max_torque)[:, 0]
    sq = _scalar_square
    costs = sq(angle_normalize(th)) + 0.1 * sq(thdot) + 0.001 * sq(u)
    newthdot = thdot + (3 * g / (2 * l) * np.sin(th) + 3.0 / (m * l**2) * u) * dt
    newthdot = np.clip(newthdot, -env.max_speed, env.max_speed)
    newth = th + newthdot * dt
    return np.stack([newth, newthdot], axis=1), -costs, np.zeros(len(states), dtype=bool)


#: Batched twins of ``step`` keyed by the exact env class.
BATCHED_STEPS: dict[type, BatchedStep] = {PendulumEnv: _pendulum_step}


def step_states(
    base: Any, states: np.ndarray, actions: np.ndarray, *, batched: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the base env's dynamics from each of ``states`` under ``actions``.

    :param base: the unwrapped base env (its ``state`` is overwritten)
    :param states: true states ``(N, d)``
    :param actions: env actions, first dimension N
    :param batched: use the env's batched twin when there is one (same results, faster)
    :return: ``(next_states (N, d) float64, rewards (N,) float64, terminated (N,) bool)``
    """
    states = np.asarray(states, dtype=np.float64)
    twin = BATCHED_STEPS.get(type(base)) if batched else None
    if twin is not None:
        return twin(base, states, np.asarray(actions))
    next_states = np.empty_like(states)
    rewards = np.empty(len(states), dtype=np.float64)
    terminated = np.empty(len(states), dtype=bool)
    clear = hasattr(base, "steps_beyond_terminated")  # CartPole: every row is a fresh step
    for i in range(len(states)):
        base.state = states[i].copy()
        if clear:
            base.steps_beyond_terminated = None
        _, rewards[i], terminated[i], _, _ = base.step(actions[i])
        next_states[i] = base.state
    return next_states, rewards, terminated
