"""One home for each fact about a base env: goal, angles, time step, horizon, oracle weights.

Every module that needs to know something about an env asks :func:`get_task` here, instead of
keeping its own table. Adding an env is a renderer, a state sampler and one :func:`register_task`
(see docs/custom-envs.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

__all__ = ["TASKS", "Task", "get_task", "register_task"]


@dataclass(frozen=True)
class Task:
    """Facts about one base env (a Gymnasium id such as ``"Pendulum-v1"``).

    :param base_id: the Gymnasium id of the base env
    :param goal_state: the regulation goal as a true state (``info["state"]`` layout)
    :param angle_indices: state indices that are angles (wrapped to [-π, π) in costs and goals)
    :param goal_angle_index: the angle the goal region of the control protocols is defined on
    :param dt_attribute: the unwrapped env's time-step attribute (``"dt"``, ``"tau"``)
    :param default_dt: the time step of ``gym.make(base_id)``
    :param lookahead_s: planning look-ahead in seconds; the default horizon is
        ``ceil(lookahead_s / dt)`` (measured: a 1 s look-ahead never swings the pendulum up even
        with the true dynamics, 2 s reaches the physical limit; docs/planners.md)
    :param horizon: a fixed default horizon in steps (overrides ``lookahead_s``)
    :param oracle_weights: per-latent-dimension weights of the StateOracle's quadratic cost
    :param strip_start: start state of the prediction strips (paper figures 3–4)
    :param terminates: the env terminates (models need a termination head to plan on return)
    :param pixel_model_kwargs: constructor arguments of the default pixel model for this env
    :param reward_fn: the env's reward as a function of a step on *state observations*,
        ``reward_fn(obs, action, next_obs) -> reward`` (torch, any leading shape, model-space
        actions: a Box scaled to [-1, 1]), as mbrl-lib's ``reward_fns``. Registered only where a
        learned head cannot work: a sparse reward that random exploration never sees
        (MountainCar's flag), a termination it seldom reaches (CartPole's track end). State
        models plan on it instead of a head (``MLP(known_reward=)``)
    :param termination_fn: the env's termination on state observations,
        ``termination_fn(obs, action, next_obs) -> bool tensor``, beside ``reward_fn``
    """

    base_id: str
    goal_state: tuple[float, ...]
    angle_indices: tuple[int, ...] = ()
    goal_angle_index: int | None = None
    dt_attribute: str | None = None
    default_dt: float | None = None
    lookahead_s: float = 2.0
    horizon: int | None = None
    oracle_weights: tuple[float, ...] | None = None
    strip_start: tuple[float, ...] | None = None
    terminates: bool = False
    pixel_model_kwargs: dict[str, Any] = field(default_factory=dict)
    reward_fn: Callable[..., torch.Tensor] | None = None
    termination_fn: Callable[..., torch.Tensor] | None = None

    def default_horizon(self, dt: float | None = None) -> int:
        """A planning horizon that can solve the task: ``ceil(lookahead_s / dt)`` steps.

        :param dt: the env's time step in seconds (default :attr:`default_dt`)
        :return: horizon in steps
        """
        if self.horizon is not None:
            return int(self.horizon)
        dt = self.default_dt if dt is None else dt
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt={dt!r} must be a positive number of seconds, e.g. 0.05")
        return max(1, math.ceil(self.lookahead_s / dt - 1e-9))

    def env_dt(self, env: gym.Env) -> float | None:
        """The time step of an env of this task (any wrappers), or ``None`` if it has none.

        :param env: the env
        :return: seconds
        """
        if self.dt_attribute is None:
            return None
        value = getattr(env.unwrapped, self.dt_attribute, None)
        return float(value) if isinstance(value, (int, float)) else None

    def goal(self) -> np.ndarray:
        """The goal state as a float64 array.

        :return: ``goal_state``
        """
        return np.asarray(self.goal_state, dtype=np.float64)


#: Registered tasks by base env id.
TASKS: dict[str, Task] = {}


def register_task(task: Task) -> Task:
    """Register (or replace) the facts of a base env.

    :param task: the :class:`Task`
    :return: the task
    """
    if not isinstance(task, Task):
        raise TypeError(f"task={task!r} is not a ccmbrl.tasks.Task")
    TASKS[task.base_id] = task
    return task


def get_task(base_id: str | gym.Env) -> Task:
    """The :class:`Task` of a base env id, a pixel env id's base, or an env instance.

    :param base_id: e.g. ``"Pendulum-v1"``, or an env (its base env id is looked up)
    :return: the task
    """
    if isinstance(base_id, gym.Env):
        from ccmbrl.envs import base_env_id

        base_id = base_env_id(base_id)
    if not isinstance(base_id, str):
        raise TypeError(f"base_id={base_id!r} is not a string: pass e.g. 'Pendulum-v1'")
    if base_id not in TASKS:
        hint = (
            " (that looks like a pixel env id: pass its base id, e.g. ccmbrl.envs.base_env_id(env))"
            if "/" in base_id
            else ""
        )
        raise ValueError(
            f"no task is registered for {base_id!r}{hint}: known are {sorted(TASKS)}; add one "
            "with ccmbrl.tasks.register_task(Task(...))"
        )
    return TASKS[base_id]


PI = math.pi
register_task(
    Task(
        "Pendulum-v1",
        goal_state=(0.0, 0.0),  # upright at rest
        angle_indices=(0,),
        goal_angle_index=0,
        dt_attribute="dt",
        default_dt=0.05,
        lookahead_s=2.0,
        # (cos θ, sin θ, θ̇): velocity weighted 0.1 as in Pendulum-v1's reward; with unit weights
        # the planner does not pump energy and never swings up
        oracle_weights=(1.0, 1.0, 0.1),
        strip_start=(PI - PI / 4, 0.0),  # π/4 from the bottom, at rest
        # the rod's angle lives on S¹, its velocity is the angle turned between two frames
        # (online pixel agent, learn(5000): return −457 with a chord-difference velocity, −193
        # with the angle; docs/why-control.md §6)
        pixel_model_kwargs={"position_dim": 2, "circle": True, "velocity": "angle"},
    )
)


def _cartpole_fallen(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> Any:
    # Gymnasium's CartPole-v1 thresholds: the cart leaves ±2.4 or the pole passes ±12°
    x, theta = next_obs[..., 0], next_obs[..., 2]
    return (x.abs() > 2.4) | (theta.abs() > 12 * 2 * PI / 360)


def _cartpole_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> Any:
    return torch.ones(next_obs.shape[:-1], dtype=next_obs.dtype, device=next_obs.device)


register_task(
    Task(
        "CartPole-v1",
        goal_state=(0.0, 0.0, 0.0, 0.0),  # centred, upright
        angle_indices=(2,),
        goal_angle_index=2,
        dt_attribute="tau",
        default_dt=0.02,
        # 1 s ahead: at 0.2 s (10 steps) even the true dynamics let the cart drift off the
        # track within 500 steps (3 of 5 episodes); at 1 s all 5 balance (docs/why-control.md)
        lookahead_s=1.0,
        oracle_weights=(0.1, 0.1, 1.0, 0.1),  # (x, ẋ, θ, θ̇)
        strip_start=(0.0, 0.0, PI / 10, 0.0),  # pole π/10 from the top
        terminates=True,
        pixel_model_kwargs={"position_dim": 4, "circle": False},
        # known, because exploration seldom reaches the track's end: a learned termination head
        # knows the pole's ±12° but not the cart's ±2.4, and every failed episode of the learned
        # agent ended there
        reward_fn=_cartpole_reward,
        termination_fn=_cartpole_fallen,
    )
)


def _mountain_car_flag(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> Any:
    # Gymnasium's MountainCarContinuous-v0: at the flag, moving right
    return (next_obs[..., 0] >= 0.45) & (next_obs[..., 1] >= 0.0)


def _mountain_car_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> Any:
    # +100 at the flag, −0.1 a² per step (the env's action space is already [-1, 1])
    flag = _mountain_car_flag(obs, action, next_obs).to(next_obs.dtype)
    return 100.0 * flag - 0.1 * action.to(next_obs.dtype).pow(2).sum(-1)


register_task(
    Task(
        "MountainCarContinuous-v0",
        goal_state=(0.45, 0.0),
        default_dt=None,
        # from rest in the valley the flag is 66 steps away at full torque (bang-bang search on
        # the env's own step): a plan must be this long to see the reward at all
        horizon=80,
        terminates=True,
        pixel_model_kwargs={"position_dim": 1, "circle": False},
        reward_fn=_mountain_car_reward,
        termination_fn=_mountain_car_flag,
    )
)
register_task(
    Task(
        "MountainCar-v0",
        goal_state=(0.5, 0.0),
        horizon=30,
        terminates=True,
        pixel_model_kwargs={"position_dim": 1, "circle": False},
    )
)
register_task(
    Task(
        "Acrobot-v1",
        goal_state=(PI, 0.0, 0.0, 0.0),  # swung up
        angle_indices=(0, 1),
        goal_angle_index=0,
        dt_attribute="dt",
        default_dt=0.2,
        lookahead_s=4.0,
        terminates=True,
        pixel_model_kwargs={"position_dim": 4, "circle": False},
    )
)
