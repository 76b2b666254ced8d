"""What :class:`~ccmbrl.agents.MPCAgent` reads from its env, as values, and the checks that an
env fits an agent.

:func:`env_facts` returns an :class:`EnvFacts` (base env id, pixel or state observations, spaces,
time step, task, default world model, planning horizon) and :func:`goal_view` a :class:`GoalView`
(the goal state and the env's observation of it); neither touches the agent, which reads the
values it needs. Both work on a single env like the agent's, a fresh copy from the env's spec
where there is one. :func:`check_spaces` and :func:`check_env_id` refuse spaces the planners
cannot handle and an env of another base env than the agent's.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from ccmbrl.envs import base_env_id, reset_to_state
from ccmbrl.models import default_model_name
from ccmbrl.planning import resolve_horizon
from ccmbrl.tasks import TASKS, Task

__all__ = [
    "EnvFacts",
    "GoalView",
    "check_env_id",
    "check_spaces",
    "env_base_id",
    "env_facts",
    "goal_view",
]


@dataclasses.dataclass(frozen=True)
class EnvFacts:
    """What an agent needs to know about its env, read once (:func:`env_facts`)."""

    #: Gymnasium id of the base env (e.g. ``"Pendulum-v1"`` under a pixel pendulum)
    base_env_id: str
    #: image observations ``(frames, H, W)`` (a pixel env), not a flat state vector
    pixel: bool
    #: the env's observation space
    observation_space: spaces.Space
    #: the env's action space
    action_space: spaces.Space
    #: the env's time step in seconds (``None`` when its task does not say where it is)
    dt: float | None
    #: the base env's registered task (``None`` for an env without one)
    task: Task | None
    #: the world model built for these observations when none is named
    default_model: str
    #: planning horizon in steps: the explicit one, else the task's look-ahead at ``dt``
    horizon: int


@dataclasses.dataclass(frozen=True)
class GoalView:
    """The state the quadratic objective steers to and the env's observation of it."""

    #: the true goal state (float64, shaped like ``info["state"]``)
    state: np.ndarray
    #: the pixel env's observation of :attr:`state`
    obs: np.ndarray
    #: the agent's own env (not a copy) was reset to the goal: reset it before stepping it
    moved_env: bool


@contextlib.contextmanager
def _single_env(env: gym.Env | VecEnv) -> Iterator[tuple[gym.Env, bool]]:
    """A single env like ``env`` (a VecEnv's first one: a fresh copy from its spec when there is
    one, closed on exit).

    :param env: a Gymnasium env (used as it is) or a VecEnv
    :return: ``(env, is_copy)``
    """
    if not isinstance(env, VecEnv):
        yield env, False
        return
    spec = env.get_attr("spec", indices=[0])[0]
    if spec is not None:
        # Monitor and other wrappers without recorded arguments cannot be re-made: drop them
        for candidate in (spec, dataclasses.replace(spec, additional_wrappers=())):
            try:
                copy = gym.make(candidate)
            except (ValueError, TypeError, gym.error.Error):
                continue
            if copy.observation_space == env.observation_space:
                try:
                    yield copy, True
                finally:
                    copy.close()
                return
            copy.close()
    # VecEnv wrappers that change the observations (VecFrameStack, VecTransposeImage, ...): the
    # goal image is rendered by the pixel env itself, so the agent must see its observations
    inner, changed = env, []
    while isinstance(inner, VecEnvWrapper):
        if inner.observation_space != inner.venv.observation_space:
            changed.append(type(inner).__name__)
        inner = inner.venv
    if changed:
        own, seen = inner.observation_space, env.observation_space
        frames = f"frames={seen.shape[0]}" if len(getattr(seen, "shape", ())) == 3 else "frames=N"
        raise ValueError(
            f"{' and '.join(changed)} changes the pixel env's observations from "
            f"{getattr(own, 'shape', own)} to {getattr(seen, 'shape', seen)}; MPCAgent plans on "
            "the pixel env's own observations (its goal image is rendered by that env): drop "
            f"{changed[0]} and stack frames in the pixel env instead, e.g. "
            f"gym.make(env_id, {frames}) or register_pixel_env(..., {frames})"
        )
    if isinstance(inner, DummyVecEnv):
        yield inner.envs[0], False
        return
    raise ValueError(
        f"cannot build a copy of the envs of {type(inner).__name__}: they have no re-makeable "
        "spec and live in other processes; register the env with gymnasium.register and pass "
        "its id, or wrap it in a DummyVecEnv"
    )


def env_facts(env: gym.Env | VecEnv, horizon: int | None = None) -> EnvFacts:
    """Read an env's facts; the env is not stepped or reset.

    :param env: the agent's env (a Gymnasium env or a VecEnv, whose first env is read)
    :param horizon: an explicit planning horizon, which wins over the task's default
        (:func:`ccmbrl.planning.resolve_horizon`)
    :return: the facts
    """
    with _single_env(env) as (single, _):
        base = base_env_id(single)
        task = TASKS.get(base)
        observation_space = single.observation_space
        return EnvFacts(
            base_env_id=base,
            pixel=len(getattr(observation_space, "shape", None) or ()) == 3,
            observation_space=observation_space,
            action_space=single.action_space,
            dt=None if task is None else task.env_dt(single),
            task=task,
            default_model=default_model_name(observation_space),
            horizon=resolve_horizon(single, horizon),
        )


def goal_view(
    env: gym.Env | VecEnv, goal_state: np.ndarray | None, *, seed: int | None, obs_dtype: Any
) -> GoalView:
    """The goal state (``goal_state``, else the task's) and the pixel env's observation of it.

    The observation is rendered by resetting a copy of the env to the goal
    (:func:`ccmbrl.envs.reset_to_state`); only an env with no re-makeable spec is reset itself,
    which :attr:`GoalView.moved_env` reports.

    :param env: the agent's env (a pixel env or a VecEnv of them)
    :param goal_state: the true state to steer to, or ``None`` for the task's goal
    :param seed: seed of the reset to the goal
    :param obs_dtype: dtype of the observation (the agent's observation space's)
    :return: the goal and its observation
    """
    with _single_env(env) as (single, is_copy):
        if goal_state is None:
            base = base_env_id(single)
            task = TASKS.get(base)
            if task is None:
                raise ValueError(
                    f"no default goal state for {base!r}: pass goal_state=<the true state to "
                    "steer to> (shaped like info['state'])"
                )
            goal_state = task.goal()
        goal_state = np.asarray(goal_state, dtype=np.float64)
        try:
            obs, _ = reset_to_state(single, goal_state, seed=seed)
        except TypeError as err:
            raise ValueError(
                f"objective='quadratic' needs a goal observation, which only a pixel env can "
                f"render ({err}): use objective='return' with a reward-head model (e.g. "
                "'MLP') on a state env"
            ) from err
        return GoalView(goal_state, np.asarray(obs, dtype=obs_dtype).copy(), not is_copy)


# -- checks ------------------------------------------------------------------------------------
def check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """Refuse spaces the planners or the world models cannot handle.

    :param observation_space: the env's observation space (a Box)
    :param action_space: the env's action space (a Box or Discrete)
    """
    if not isinstance(action_space, (spaces.Box, spaces.Discrete)):
        raise TypeError(
            f"action space {action_space!r} is not supported by MPCAgent: planners handle "
            "gymnasium.spaces.Box and Discrete actions"
        )
    if not isinstance(observation_space, spaces.Box):
        raise TypeError(
            f"observation space {observation_space!r} is not supported: MPCAgent needs "
            "Box observations (images of a pixel env, or a flat state vector)"
        )


def env_base_id(env: Any) -> str | None:
    """The base Gymnasium id under an env, VecEnv or env id (``None`` when it cannot be told),
    read without copying the env.

    :param env: a Gymnasium env, an SB3 VecEnv or an env id
    :return: e.g. ``"Pendulum-v1"``
    """
    # base_env_id returns an unregistered id as it is; here it names no env to compare against
    if isinstance(env, str) and env not in gym.registry:
        return None
    return base_env_id(env, default=None)


def check_env_id(expected: str | None, env: Any, what: str) -> None:
    """Refuse an env of another base env than the agent was built for.

    :param expected: the agent's ``base_env_id``
    :param env: the new env
    :param what: the action, for the message (e.g. ``"load 'mpc.zip' onto"``)
    """
    got = env_base_id(env)
    if expected is not None and got is not None and got != expected:
        raise ValueError(
            f"cannot {what} this env: the agent was trained on {expected!r} but the env is "
            f"{got!r} (same spaces or not, its dynamics differ); pass an env of {expected!r}, "
            "or build a new agent for this env"
        )
