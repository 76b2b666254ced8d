"""Evaluation protocols and the original-space score: start states, goal region, true cost.

Protocols (:data:`PROTOCOLS`) fix start states, episode length, goal region and planner settings:

- ``pendulum-hanging`` — the paper's code: θ ∈ [π − 0.5, π + 0.5] (hanging), at rest, 120 steps.
- ``pendulum-swingup`` / ``pendulum-balance`` / ``cartpole`` — the PCC time-in-goal protocols.
- ``pendulum-upright`` — balancing from nudged starts, 0.1 ≤ |θ| ≤ 0.35 and |θ̇| ≤ 0.5 (inside
  the goal, and inside the torque limit's reach: at rest, gravity beats the 2 N·m motor beyond
  |θ| ≈ 0.41), 50 steps: where the local model near the goal decides, unlike the identical
  starts of ``pendulum-balance``.
  Cart-pole starts within ±π/16 rather than PCC's ±π/8: Gymnasium's CartPole-v1 terminates at
  12°, so a ±π/8 start would end at the first step (and the goal |θ| ≤ π/10 contains every
  non-terminal state: time-in-goal is the fraction of the 50 steps the pole stays up).

Angles follow Gymnasium: θ = 0 is upright for both the pendulum and the cart-pole. The env facts
(goal state, angle indices, goal angle, default protocol) live in the env's record
(:class:`ccmbrl.envs.EnvRecord`; its task through :mod:`ccmbrl.tasks`) and are read from there
when used, so a record registered later is seen too. Protocols are keyed by their own name, not
by env: an env may have several (the pendulum has three); its record names its default one
(:func:`default_protocol`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ccmbrl.envs import ENV_RECORDS, base_env_id, get_env_record
from ccmbrl.tasks import get_task

__all__ = [
    "PROTOCOLS",
    "Protocol",
    "action_vector",
    "check_protocol",
    "default_protocol",
    "get_protocol",
    "quadratic_state_cost",
    "state_feature_names",
    "state_features",
    "wrap_angle",
]


def wrap_angle(x: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-π, π).

    :param x: angles in radians
    :return: wrapped angles
    """
    return (np.asarray(x, dtype=np.float64) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Protocol:
    """A closed-loop evaluation protocol: start states, length, goal region, planner settings.

    Start states are drawn uniformly per state dimension from ``start_low``/``start_high``; with
    ``mirror`` the goal angle's sign is flipped at random (both sides of the goal).

    :param name: preset name
    :param base_id: Gymnasium id of the base env (``"Pendulum-v1"``, ``"CartPole-v1"``)
    :param start_low: lower bound of the start state, per dimension
    :param start_high: upper bound of the start state, per dimension
    :param steps: control steps per episode
    :param goal_radius: the goal region is ``|wrap(θ)| ≤ goal_radius`` on the goal angle
    :param n_starts: number of start states per model
    :param horizon: planning horizon
    :param q: weight of the latent state cost ``q·|z − z_g|²``
    :param r: weight of the latent action cost ``r·|a|²`` (model-space actions)
    :param mirror: randomly flip the sign of the goal entry of each start
    :param goal_index: the state entry the goal region is on (default: the task's goal angle);
        the region is ``|x_i − goal_i| ≤ goal_radius``, wrapped when entry ``i`` is an angle
    """

    name: str
    base_id: str
    start_low: tuple[float, ...]
    start_high: tuple[float, ...]
    steps: int
    goal_radius: float
    n_starts: int = 10
    horizon: int = 10
    q: float = 1.0
    r: float = 0.01
    mirror: bool = False
    goal_index: int | None = None

    def _goal_index(self) -> int:
        index = (
            get_task(self.base_id).goal_angle_index if self.goal_index is None else self.goal_index
        )
        if index is None:
            raise ValueError(
                f"protocol {self.name!r}: the task of {self.base_id} has no goal angle, so say "
                "which state entry the goal region is on: Protocol(..., goal_index=i)"
            )
        return int(index)

    def start_states(self, seed: int = 0, n: int | None = None) -> np.ndarray:
        """Fixed, seeded start states ``(n, d)`` (same seed → same states).

        :param seed: seed of the start-state generator
        :param n: number of states (default ``n_starts``)
        :return: float64 array
        """
        n = self.n_starts if n is None else int(n)
        if n <= 0:
            raise ValueError(f"n={n} start states requested: ask for at least one")
        rng = np.random.default_rng(seed)
        low, high = np.asarray(self.start_low), np.asarray(self.start_high)
        states = rng.uniform(low, high, size=(n, low.size))
        if self.mirror:
            states[:, self._goal_index()] *= rng.choice([-1.0, 1.0], size=n)
        return states

    def in_goal(self, states: np.ndarray) -> np.ndarray:
        """Whether each state ``(..., d)`` lies in the goal region.

        :param states: true states
        :return: bool array ``(...)``
        """
        task, i = get_task(self.base_id), self._goal_index()
        d = np.asarray(states, dtype=np.float64)[..., i] - task.goal_state[i]
        if i in task.angle_indices:
            d = wrap_angle(d)
        return np.abs(d) <= self.goal_radius


PI = math.pi
_CP = PI / 16  # CartPole-v1 terminates at 12°: starts must lie inside (PCC's ±π/8 would not)
# fmt: off
#: Named protocols; see the module docstring and REFERENCE.md.
PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (
    Protocol("pendulum-hanging", "Pendulum-v1", (PI - 0.5, 0.0), (PI + 0.5, 0.0), 120, PI / 6, 15),
    Protocol("pendulum-swingup", "Pendulum-v1", (0.9 * PI, 0.0), (0.95 * PI, 0.0), 100, PI / 6,
             10, q=50.0, r=1.0, mirror=True),
    Protocol("pendulum-balance", "Pendulum-v1", (0.0, 0.0), (0.0, 0.0), 100, PI / 6, 10,
             q=50.0, r=1.0),
    Protocol("pendulum-upright", "Pendulum-v1", (0.1, -0.5), (0.35, 0.5), 50, PI / 6, 10,
             q=50.0, r=1.0, mirror=True),
    Protocol("cartpole", "CartPole-v1", (0.0, 0.0, -_CP, 0.0), (0.0, 0.0, _CP, 0.0), 50, PI / 10,
             10, horizon=5, q=100.0, r=1.0),
)}
# fmt: on


def get_protocol(name: str | Protocol) -> Protocol:
    """The protocol preset called ``name`` (a :class:`Protocol` is returned unchanged).

    :param name: a key of :data:`PROTOCOLS`
    :return: the protocol
    """
    if isinstance(name, Protocol):
        return name
    if name not in PROTOCOLS:
        raise ValueError(f"unknown protocol {name!r}: choose one of {sorted(PROTOCOLS)}")
    return PROTOCOLS[name]


def default_protocol(env: str | gym.Env) -> Protocol:
    """The default evaluation protocol of an env: the one its record names (``protocol=``).

    :param env: an env, a pixel env id or a base env id, e.g. ``"ccmbrl/PixelCartPole-v1"``
    :return: the protocol
    """
    record = get_env_record(env)
    if record.protocol is None:
        raise ValueError(
            f"{record.base_id!r} names no default protocol: pass a Protocol(...) for it, or "
            f"register one with its record, EnvRecord({record.base_id!r}, ..., protocol=name)"
        )
    return get_protocol(record.protocol)


def check_protocol(protocol: str | Protocol, env: gym.Env) -> Protocol:
    """The protocol (see :func:`get_protocol`), checked to be one for ``env``'s base env.

    :param protocol: a :class:`Protocol` or a key of :data:`PROTOCOLS`
    :param env: the (pixel) env it is run on
    :return: the protocol
    """
    protocol = get_protocol(protocol)
    base = base_env_id(env)
    if base != protocol.base_id:
        raise ValueError(
            f"protocol {protocol.name!r} is for {protocol.base_id}, but the env wraps {base}: "
            "pick a protocol for this env"
        )
    return protocol


def action_vector(space: gym.Space, action: Any) -> np.ndarray:
    """The action as the vector ``u`` of the original-space cost ``uᵀRu``.

    A Box action is used as it is; a Discrete action is mapped to [-1, 1] (for CartPole's two
    forces: −1 / +1, the paper's convention).

    :param space: the env's action space
    :param action: one env action
    :return: float64 vector
    """
    if isinstance(space, gym.spaces.Discrete):
        n = int(space.n)
        k = int(np.asarray(action)) - int(space.start)
        return np.array([0.0 if n == 1 else 2.0 * k / (n - 1) - 1.0])
    return np.asarray(action, dtype=np.float64).reshape(-1)


def quadratic_state_cost(
    states: np.ndarray,
    actions: np.ndarray,
    goal: np.ndarray,
    *,
    Q: float | np.ndarray = 1.0,
    R: float | np.ndarray = 0.01,
    angle_indices: Sequence[int] = (),
) -> float:
    """Original-space cost ``Σ_t (x_tᵀQx_t + u_tᵀRu_t)``, ``x = state − goal`` with angles wrapped.

    :param states: true states ``(T, d)`` (after each action)
    :param actions: cost vectors ``(T, m)`` (see :func:`action_vector`)
    :param goal: goal state ``(d,)``
    :param Q: scalar or ``(d, d)`` state weight
    :param R: scalar or ``(m, m)`` action weight
    :param angle_indices: indices of ``states`` that are angles
    :return: the summed cost
    """
    x = np.asarray(states, dtype=np.float64) - np.asarray(goal, dtype=np.float64)
    for i in angle_indices:
        x[..., i] = wrap_angle(x[..., i])
    u = np.asarray(actions, dtype=np.float64).reshape(len(x), -1)
    Qm = np.eye(x.shape[-1]) * Q if np.ndim(Q) == 0 else np.asarray(Q)
    Rm = np.eye(u.shape[-1]) * R if np.ndim(R) == 0 else np.asarray(R)
    return float(np.einsum("ti,ij,tj->", x, Qm, x) + np.einsum("ti,ij,tj->", u, Rm, u))


def state_features(states: np.ndarray, base_id: str | None) -> np.ndarray:
    """True states with each angle replaced by (cos θ, sin θ), so a probe can fit them.

    :param states: ``(..., d)``
    :param base_id: base env id (its task's ``angle_indices``)
    :return: ``(..., d + #angles)``
    """
    states = np.asarray(states, dtype=np.float64)
    angles = _angle_indices(base_id)
    cols = []
    for i in range(states.shape[-1]):
        if i in angles:
            cols += [np.cos(states[..., i]), np.sin(states[..., i])]
        else:
            cols.append(states[..., i])
    return np.stack(cols, -1)


def state_feature_names(d: int, base_id: str | None) -> list[str]:
    """Names of :func:`state_features`' columns (``cos_x0``, ``sin_x0``, ``x1``, …).

    :param d: state size
    :param base_id: base env id
    :return: names
    """
    angles = _angle_indices(base_id)
    names: list[str] = []
    for i in range(d):
        names += [f"cos_x{i}", f"sin_x{i}"] if i in angles else [f"x{i}"]
    return names


def _angle_indices(base_id: str | None) -> tuple[int, ...]:
    """The angle indices of an env's record (none for an env without a record)."""
    record = None if base_id is None else ENV_RECORDS.get(base_env_id(base_id))
    return () if record is None else record.angle_indices
