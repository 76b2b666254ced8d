"""The one horizon resolver: the task's look-ahead for the env's time step, or an override."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ccmbrl.envs import base_env_id
from ccmbrl.tasks import TASKS, Task

__all__ = ["DEFAULT_HORIZON", "check_horizon", "resolve_horizon"]

#: The horizon of a planner built without one, and of an env that registers no task.
DEFAULT_HORIZON = 10


def check_horizon(horizon: Any) -> int:
    """A planning horizon, checked: a whole number of steps >= 1 (not a bool).

    :param horizon: the value to check
    :return: it, as an ``int``
    """
    if (
        isinstance(horizon, (bool, np.bool_))
        or not isinstance(horizon, (int, np.integer))
        or horizon < 1
    ):
        raise ValueError(
            f"horizon={horizon!r} must be a positive whole number of steps (e.g. horizon=10), "
            "or None for the task's default"
        )
    return int(horizon)


def resolve_horizon(
    env_or_task: gym.Env | Task | str | None, horizon: int | None = None, *, dt: float | None = None
) -> int:
    """The planning horizon in steps: ``horizon`` when given, else the task's default.

    The default is :meth:`ccmbrl.tasks.Task.default_horizon` for the env's time step (2 s ahead
    for the pendulum, 1 s for the cart-pole); an env or id without a registered task gets
    :data:`DEFAULT_HORIZON`. Every caller that plans asks here, so the agent, the demo, the sweep
    and the evaluator agree on where a horizon comes from: an evaluation protocol's horizon
    (``Protocol.horizon``) is passed as the explicit ``horizon``.

    :param env_or_task: an env (pixel or base; its time step is read), a
        :class:`~ccmbrl.tasks.Task`, an env id (base or pixel), or ``None`` (no task)
    :param horizon: the explicit horizon, which wins (a whole number >= 1)
    :param dt: the time step in seconds (default: the env's, or the task's ``default_dt``)
    :return: horizon in steps
    """
    if horizon is not None:
        return check_horizon(horizon)
    task = env_or_task if isinstance(env_or_task, Task) else None
    if isinstance(env_or_task, (str, gym.Env)):
        # an env without a spec, or an id without a record, has no task to ask
        task = TASKS.get(base_env_id(env_or_task, default=None) or "")
        if task is not None and dt is None and isinstance(env_or_task, gym.Env):
            dt = task.env_dt(env_or_task)
    elif env_or_task is not None and task is None:
        raise TypeError(
            f"env_or_task={env_or_task!r} is not an env, a Task or a base env id: pass e.g. "
            "gym.make('Pendulum-v1') or 'Pendulum-v1'"
        )
    if task is None:
        return DEFAULT_HORIZON
    return task.default_horizon(dt)
