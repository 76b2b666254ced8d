"""One record per env: every fact ccmbrl knows about a base env, in one :class:`EnvRecord`.

The record is keyed by the Gymnasium id of the base env (``"Pendulum-v1"``) and holds its pixel
view (pixel id, image size, renderer), its states (sampler, configuration, angles, termination
limits), its time step and planning horizon, its task (goal, reward and termination on states),
the true-dynamics oracle's facts and its default evaluation protocol. It is registered once, by
:func:`ccmbrl.envs.register_env`; the older per-fact tables (``RENDERERS``,
``BUILTIN_PIXEL_ENVS``, ``ccmbrl.tasks.TASKS``) are read-only views of these records, and the older
registration functions (``register_state_sampler``, ``ccmbrl.tasks.register_task``) update the
record of their env.

This module sits at the bottom of ``ccmbrl.envs``: it imports nothing of ccmbrl, so every other
module (renderers, samplers, wrappers, ``ccmbrl.tasks``, the oracle) can ask it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import KW_ONLY, dataclass, field
from types import MappingProxyType
from typing import Any, Generic, TypeVar

import gymnasium as gym
import numpy as np

__all__ = ["CONFIGURATION_KINDS", "EnvRecord", "RecordView", "StateSampler"]

#: A state sampler: ``fn(rng: np.random.Generator, n: int) -> (n, d)`` float64 true states.
StateSampler = Callable[[np.random.Generator, int], np.ndarray]

#: The kinds of configuration coordinate :attr:`EnvRecord.configuration` may list.
CONFIGURATION_KINDS = ("angle", "linear")

T = TypeVar("T")


@dataclass(frozen=True)
class EnvRecord:
    """Everything ccmbrl knows about one base env (a Gymnasium id such as ``"Pendulum-v1"``).

    Every field but ``base_id`` may be left out: a user's env may have only a renderer and a
    sampler. A record with a ``goal_state`` is a *task* (``ccmbrl.tasks.Task`` is this class):
    the planners, the agent and the evaluator can steer it. The fields after
    ``termination_fn`` are keyword-only.

    :param base_id: the Gymnasium id of the base env
    :param goal_state: the regulation goal as a true state (``info["state"]`` layout); ``None``
        when the env has no task
    :param angle_indices: state indices that are angles (wrapped to [-π, π) in costs and goals)
    :param goal_angle_index: the angle the goal region of the control protocols is defined on
    :param dt_attribute: the unwrapped env's time-step attribute (``"dt"``, ``"tau"``)
    :param default_dt: the time step of ``gym.make(base_id)``
    :param lookahead_s: planning look-ahead in seconds; the default horizon is
        ``ceil(lookahead_s / dt)`` (docs/planners.md shows why the pendulum needs 2 s)
    :param horizon: a fixed default horizon in steps (overrides ``lookahead_s``)
    :param oracle_weights: per-latent-dimension weights of the StateOracle's quadratic cost
    :param strip_start: start state of the prediction strips (paper figures 3–4)
    :param terminates: the env terminates (models need a termination head to plan on return)
    :param pixel_model_kwargs: deprecated (a model option, not a fact of the env): describe the
        env with ``configuration`` and let the model derive its options from it
    :param reward_fn: the env's reward as a function of a step on *state observations*,
        ``reward_fn(obs, action, next_obs) -> reward`` (torch, any leading shape, model-space
        actions: a Box scaled to [-1, 1]), as mbrl-lib's ``reward_fns``. Registered only where a
        learned head cannot work: a sparse reward that random exploration never sees
        (MountainCar's flag), a termination it seldom reaches (CartPole's track end). State
        models plan on it instead of a head (``MLP(known_reward=)``)
    :param termination_fn: the env's termination on state observations,
        ``termination_fn(obs, action, next_obs) -> bool tensor``, beside ``reward_fn``
    :param configuration: the kind of each configuration coordinate of the state (its positions,
        not their velocities), each ``"angle"`` or ``"linear"``: pendulum ``("angle",)``,
        cart-pole ``("linear", "angle")``, acrobot ``("angle", "angle")``; ``()`` when unknown.
        Models derive their latent layout from it (``FrameAE.task_defaults``)
    :param limits: termination thresholds, one per state coordinate (``None``: unbounded): the
        episode ends once ``|state_i| > limits[i]`` for any ``i`` (CartPole ``(2.4, None, 12°,
        None)``); see :meth:`beyond_limits` / :meth:`within_limits`
    :param pixel_id: the Gymnasium id of the env's pixel version, registered with the record
    :param image_size: image size ``(H, W)`` of the pixel version
    :param frames: stacked frames of the pixel version
    :param renderer: ``renderer(state, size) -> uint8 (H, W)`` drawing the env's true state, or
        ``None`` (the pixel version then uses the env's own ``render()``)
    :param state_sampler: ``fn(rng, n) -> (n, d)`` uniform true states for ``collect(...,
        sampler="uniform")`` and the prediction errors (``ccmbrl.envs.box_sampler(low, high)``)
    :param oracle_family: which of ``StateOracle``'s exact dynamics the env has (``"Pendulum"``,
        ``"CartPole"``), or ``None``
    :param physics: the physics constants of ``gym.make(base_id)`` that the oracle's dynamics
        read (the time step is ``default_dt``, read from ``dt_attribute`` on an env)
    :param protocol: the name of the env's default evaluation protocol
        (a key of ``ccmbrl.evaluation.PROTOCOLS``)
    :param action_lag: steps before an action shows in the rendered frames: 0 where the next
        frame shows it (semi-implicit Euler, RK4: the velocity changes first, then moves the
        positions), 1 where the positions move with the *old* velocities (explicit Euler:
        Gymnasium's CartPole), so a frame pair alone is no state. Pixel models read it
        (``FrameAE.task_defaults``: the previous action in the latent)
    """

    base_id: str
    goal_state: tuple[float, ...] | None = None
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
    reward_fn: Callable[..., Any] | None = None
    termination_fn: Callable[..., Any] | None = None
    # New fields are keyword-only, so a Task(...) call written for the older fields keeps its
    # positional meaning.
    _: KW_ONLY
    configuration: tuple[str, ...] = ()
    limits: tuple[float | None, ...] = ()
    pixel_id: str | None = None
    image_size: tuple[int, int] | None = None
    frames: int = 2
    renderer: Callable[..., np.ndarray] | None = None
    state_sampler: StateSampler | None = None
    oracle_family: str | None = None
    physics: Mapping[str, Any] | None = None
    protocol: str | None = None
    action_lag: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.base_id, str) or not self.base_id:
            raise TypeError(
                f"base_id={self.base_id!r} must be a non-empty Gymnasium id, e.g. 'Pendulum-v1'"
            )
        set_ = object.__setattr__  # frozen: normalise the given values once, here
        for name in ("goal_state", "oracle_weights", "strip_start"):
            value = getattr(self, name)
            if value is not None:
                set_(self, name, tuple(float(v) for v in value))
        set_(self, "angle_indices", tuple(int(i) for i in self.angle_indices))
        kinds = tuple(self.configuration)
        bad = [k for k in kinds if k not in CONFIGURATION_KINDS]
        if isinstance(self.configuration, str) or bad:
            raise ValueError(
                f"configuration={self.configuration!r} must be a tuple with one entry per "
                f"configuration coordinate, each one of {CONFIGURATION_KINDS}: e.g. ('angle',) "
                "for a pendulum, ('linear', 'angle') for a cart-pole"
            )
        set_(self, "configuration", kinds)
        set_(self, "limits", tuple(None if v is None else float(v) for v in self.limits))
        if self.image_size is not None:
            set_(self, "image_size", tuple(int(v) for v in self.image_size))
        for name in ("renderer", "state_sampler", "reward_fn", "termination_fn"):
            value = getattr(self, name)
            if value is not None and not callable(value):
                raise TypeError(
                    f"{name}={value!r} is not callable: pass a function (see the EnvRecord "
                    "docstring for its signature) or None"
                )
        if self.physics is not None:
            set_(self, "physics", MappingProxyType(dict(self.physics)))
        lag = self.action_lag
        if isinstance(lag, bool) or not isinstance(lag, int) or lag < 0:
            raise ValueError(
                f"action_lag={lag!r} must be a whole number of steps >= 0: 0 where the next "
                "frame shows an action, 1 for explicit Euler (positions moved by the old "
                "velocities)"
            )

    # -- time ------------------------------------------------------------------------------------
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
        """The time step of an env of this record (any wrappers), or ``None`` if it has none.

        :param env: the env
        :return: seconds
        """
        if self.dt_attribute is None:
            return None
        value = getattr(env.unwrapped, self.dt_attribute, None)
        return float(value) if isinstance(value, (int, float)) else None

    # -- states ----------------------------------------------------------------------------------
    def goal(self) -> np.ndarray:
        """The goal state as a float64 array.

        :return: ``goal_state``
        :raises ValueError: when the record has no goal
        """
        if self.goal_state is None:
            raise ValueError(
                f"{self.base_id!r} has no goal state: register one with "
                f"ccmbrl.tasks.register_task(Task({self.base_id!r}, goal_state=(...)))"
            )
        return np.asarray(self.goal_state, dtype=np.float64)

    def beyond_limits(self, states: Any) -> Any:
        """Whether each state lies outside :attr:`limits` (the env has terminated there).

        :param states: true states ``(..., d)``, a NumPy array or a torch tensor
        :return: bool array / tensor ``(...)``
        :raises ValueError: when the record has no limits
        """
        return self._compare_limits(states, inside=False)

    def within_limits(self, states: Any) -> Any:
        """Whether each state lies inside :attr:`limits` (``|state_i| <= limits[i]`` for all i).

        :param states: true states ``(..., d)``, a NumPy array or a torch tensor
        :return: bool array / tensor ``(...)``
        :raises ValueError: when the record has no limits
        """
        return self._compare_limits(states, inside=True)

    def _compare_limits(self, states: Any, *, inside: bool) -> Any:
        # written on the operators NumPy and torch share, so the envs package needs no torch
        out = None
        for i, limit in enumerate(self.limits):
            if limit is None:
                continue
            size = abs(states[..., i])
            test = size <= limit if inside else size > limit
            out = test if out is None else (out & test if inside else out | test)
        if out is None:
            raise ValueError(
                f"{self.base_id!r} has no termination limits: register them with "
                "EnvRecord(..., limits=(...)), one threshold (or None) per state coordinate"
            )
        return out


#: The records by base env id: the one registry (``ccmbrl.envs.register_env`` writes it).
_RECORDS: dict[str, EnvRecord] = {}


class RecordView(Mapping[str, T], Generic[T]):
    """A live, read-only view of one fact of every env record that has it, keyed like the record.

    :param name: the view's public name (for its error messages)
    :param fact: ``fact(record) -> value``, or ``None`` where the record lacks the fact
    :param key: ``key(record) -> key`` of the view (default ``None``: the base id)
    :param register_with: the function that registers the fact, named in errors on writes
    """

    def __init__(
        self,
        name: str,
        fact: Callable[[EnvRecord], T | None],
        *,
        key: Callable[[EnvRecord], str | None] | None = None,
        register_with: str = "ccmbrl.envs.register_env(EnvRecord(...))",
    ) -> None:
        self._name, self._fact, self._key, self._register_with = name, fact, key, register_with

    def _pairs(self) -> Iterator[tuple[str, T]]:
        for record in list(_RECORDS.values()):
            key = record.base_id if self._key is None else self._key(record)
            value = self._fact(record)
            if value is not None and key is not None:
                yield key, value

    def __getitem__(self, key: str) -> T:
        if self._key is None:  # keyed like the registry: one lookup
            record = _RECORDS.get(key) if isinstance(key, str) else None
            value = None if record is None else self._fact(record)
            if value is None:
                raise KeyError(key)
            return value
        for k, value in self._pairs():
            if k == key:
                return value
        raise KeyError(key)

    def __iter__(self) -> Iterator[str]:
        return (k for k, _ in self._pairs())

    def __len__(self) -> int:
        return sum(1 for _ in self._pairs())

    def __setitem__(self, key: str, value: Any) -> None:
        raise TypeError(
            f"{self._name} is a read-only view of the env records: register {key!r} with "
            f"{self._register_with} instead"
        )

    def __delitem__(self, key: str) -> None:
        raise TypeError(
            f"{self._name} is a read-only view of the env records: re-register {key!r} with "
            f"{self._register_with} instead of deleting it"
        )

    def __repr__(self) -> str:
        return f"{self._name}({dict(self._pairs())!r})"
