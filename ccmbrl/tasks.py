"""Tasks: the env records that have a goal, asked through :func:`get_task`.

Every fact about an env lives in its record (:class:`ccmbrl.envs.EnvRecord`, one per base env,
registered with :func:`ccmbrl.envs.register_env`). A :class:`Task` *is* such a record; a record
with a ``goal_state`` is a task: the planners, the agent and the evaluator can steer it. This
module is the front door for them: :func:`get_task`, :func:`register_task` and :data:`TASKS`, a
read-only view of the records that are tasks. Adding an env is one :func:`register_env`, or a
renderer, a state sampler and one :func:`register_task` (docs/custom-envs.md).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym

from ccmbrl.envs import ENV_RECORDS, EnvRecord, RecordView, base_env_id, register_env

__all__ = ["TASKS", "TASK_FIELDS", "Task", "get_task", "register_task"]

#: A task: an env record with a goal state (the same class, under the name the API has used).
Task = EnvRecord

#: The record fields a ``Task`` had before the records: :func:`register_task` replaces these, as
#: it always has; the rest of the record (pixel view, sampler, configuration, limits, oracle
#: facts, protocol), once in tables of their own, it keeps unless the task sets them.
TASK_FIELDS = (
    "base_id",
    "goal_state",
    "angle_indices",
    "goal_angle_index",
    "dt_attribute",
    "default_dt",
    "lookahead_s",
    "horizon",
    "oracle_weights",
    "strip_start",
    "terminates",
    "pixel_model_kwargs",
    "reward_fn",
    "termination_fn",
)

#: The tasks by base env id: a read-only view of the env records that have a goal state.
TASKS: RecordView[Task] = RecordView(
    "TASKS",
    lambda record: record if record.goal_state is not None else None,
    register_with="ccmbrl.tasks.register_task(Task(base_id, goal_state=...))",
)


def register_task(task: Task) -> Task:
    """Register (or replace) the task of a base env: the task fields of its record.

    The fields a ``Task`` has always had (:data:`TASK_FIELDS`: goal, angles, time step, horizon,
    oracle weights, strip start, termination, reward) are replaced; the rest of the env's record
    (its pixel view, state sampler, configuration, limits, oracle facts, default protocol) is
    kept unless the task sets it.

    :param task: the :class:`Task`, with a ``goal_state``
    :return: the registered record
    """
    if not isinstance(task, Task):
        raise TypeError(
            f"task={task!r} is not a ccmbrl.tasks.Task: build one with "
            "Task(base_id, goal_state=(...), ...)"
        )
    if task.goal_state is None:
        raise ValueError(
            f"Task({task.base_id!r}) has no goal_state: a task is steered to a goal, so pass "
            "goal_state=(...) (a true state, info['state'] layout); register an env without one "
            "with ccmbrl.envs.register_env(EnvRecord(...))"
        )
    old = ENV_RECORDS.get(task.base_id)
    if old is not None:
        defaults = {f.name: _default(f) for f in dataclasses.fields(Task)}
        kept = {
            name: getattr(old, name)
            for name in defaults
            if name not in TASK_FIELDS and getattr(task, name) == defaults[name]
        }
        task = dataclasses.replace(task, **kept)
    return register_env(task)


def _default(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


def get_task(base_id: str | gym.Env) -> Task:
    """The :class:`Task` of a base env id, a pixel env id's base, or an env instance.

    :param base_id: e.g. ``"Pendulum-v1"`` or ``"ccmbrl/PixelPendulum-v1"``, or an env (its
        base env id is looked up with :func:`ccmbrl.envs.base_env_id`)
    :return: the task
    """
    if not isinstance(base_id, (str, gym.Env)):
        raise TypeError(f"base_id={base_id!r} is not a string: pass e.g. 'Pendulum-v1'")
    base = base_env_id(base_id)
    if base not in TASKS:
        raise ValueError(
            f"no task is registered for {base!r}: known are {sorted(TASKS)}; add one with "
            "ccmbrl.tasks.register_task(Task(...))"
        )
    return TASKS[base]
