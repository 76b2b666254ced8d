"""Evaluation of world models: closed-loop MPC cost, time-in-goal, controllability, prediction.

Everything that measures a model runs through :func:`run_mpc`, one closed-loop runner: the pixel
env is put in a start state with ``reset_to_state``, each step the *real* observation is re-encoded
(``latent_fn(obs, info)``), the planner plans in latent space and only its first action is applied.
The same runner drives a learned model and :class:`ccmbrl.planning.StateOracle` (whose latent is the
true state), so their numbers are comparable.

Protocols (:data:`PROTOCOLS`) fix start states, episode length, goal region and planner settings:

- ``pendulum-hanging`` — the paper's code: θ ∈ [π − 0.5, π + 0.5] (hanging), at rest, 120 steps.
- ``pendulum-swingup`` / ``pendulum-balance`` / ``cartpole`` — the PCC time-in-goal protocols.
  Cart-pole starts within ±π/16 rather than PCC's ±π/8: Gymnasium's CartPole-v1 terminates at
  12°, so a ±π/8 start would end at the first step (and the goal |θ| ≤ π/10 contains every
  non-terminal state: time-in-goal is the fraction of the 50 steps the pole stays up).

Angles follow Gymnasium: θ = 0 is upright for both the pendulum and the cart-pole.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl._atomic import atomic_path
from ccmbrl.control import log_det_gramian, log_min_eig_gramian
from ccmbrl.envs import base_env_id, reset_to_state
from ccmbrl.models.base import WorldModel, to_model_action
from ccmbrl.tasks import TASKS

LatentFn = Callable[[np.ndarray, dict], torch.Tensor]

#: State indices that are angles (wrapped to [-π, π) before any cost or goal test), by base env id
#: (derived from :mod:`ccmbrl.tasks`, the one home of these facts).
ANGLE_INDICES: dict[str, tuple[int, ...]] = {k: t.angle_indices for k, t in TASKS.items()}

#: Index of the angle the goal region is defined on, by base env id (from :mod:`ccmbrl.tasks`).
GOAL_ANGLE_INDEX: dict[str, int] = {
    k: t.goal_angle_index for k, t in TASKS.items() if t.goal_angle_index is not None
}

#: Start states of the prediction strips (paper figures 3–4), Gymnasium convention (θ = 0 up):
#: pendulum π/4 from the bottom at rest; cart-pole pole π/10 from the top at rest.
STRIP_STARTS: dict[str, tuple[float, ...]] = {
    k: t.strip_start for k, t in TASKS.items() if t.strip_start is not None
}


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
    :param mirror: randomly flip the sign of the goal angle of each start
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
            idx = GOAL_ANGLE_INDEX[self.base_id]
            states[:, idx] *= rng.choice([-1.0, 1.0], size=n)
        return states

    def in_goal(self, states: np.ndarray) -> np.ndarray:
        """Whether each state ``(..., d)`` lies in the goal region.

        :param states: true states
        :return: bool array ``(...)``
        """
        theta = wrap_angle(np.asarray(states)[..., GOAL_ANGLE_INDEX[self.base_id]])
        return np.abs(theta) <= self.goal_radius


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


# ---------------------------------------------------------------------------------------------
# Closed-loop MPC
# ---------------------------------------------------------------------------------------------
def encoder_latent_fn(model: WorldModel) -> LatentFn:
    """A ``latent_fn`` that encodes the observation with ``model`` (posterior mean).

    :param model: the world model
    :return: ``(obs, info) -> (1, n)`` latent tensor
    """

    def latent(obs: np.ndarray, info: dict) -> torch.Tensor:
        with torch.no_grad():
            return model.encode(torch.as_tensor(obs).unsqueeze(0)).mean

    return latent


def oracle_latent_fn(oracle: Any) -> LatentFn:
    """A ``latent_fn`` for :class:`ccmbrl.planning.StateOracle`: the latent of ``info["state"]``.

    :param oracle: an object with ``state_to_latent(state)``
    :return: ``(obs, info) -> (1, n)`` latent tensor
    """

    def latent(obs: np.ndarray, info: dict) -> torch.Tensor:
        z = torch.as_tensor(oracle.state_to_latent(np.asarray(info["state"])), dtype=torch.float32)
        return z.reshape(1, -1)

    return latent


#: Per-dimension latent weights of the StateOracle's cost (its latent is the true state), by base
#: env id (from :mod:`ccmbrl.tasks`): velocities weighted 0.1 as in Pendulum-v1's reward. With unit
#: weights the planner will not pump energy and never swings the pendulum up.
ORACLE_Q: dict[str, tuple[float, ...]] = {
    k: t.oracle_weights for k, t in TASKS.items() if t.oracle_weights is not None
}


def oracle_cost(oracle: Any, env: gym.Env, protocol: str | Protocol) -> Any:
    """The latent cost of a ``StateOracle`` under ``protocol``: :data:`ORACLE_Q` times ``q``.

    :param oracle: a :class:`ccmbrl.planning.StateOracle`
    :param env: its pixel env
    :param protocol: the protocol (its ``q`` and ``r`` scale the cost)
    :return: a ``QuadraticCost``
    """
    from ccmbrl.planning import QuadraticCost, goal_state_for

    protocol, base = get_protocol(protocol), base_env_id(env)
    z_goal = goal_latent(env, goal_state_for(base), oracle_latent_fn(oracle))
    weights = torch.tensor(ORACLE_Q.get(base, (1.0,) * z_goal.shape[-1])) * protocol.q
    return QuadraticCost(z_goal, Q=torch.diag(weights), R=protocol.r)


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


@dataclass
class Rollout:
    """One closed-loop episode.

    :param states: true states ``(T + 1, d)``, the start state first
    :param actions: env actions applied, ``(T, ...)``
    :param rewards: env rewards ``(T,)``
    :param terminated: whether the env terminated before ``steps``
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminated: bool = False
    info: dict = field(default_factory=dict)

    @property
    def ret(self) -> float:
        """The episode return (sum of env rewards)."""
        return float(np.sum(self.rewards))


def run_mpc(
    model: WorldModel,
    env: gym.Env,
    planner: Any,
    cost: Any,
    start_state: np.ndarray,
    steps: int,
    *,
    latent_fn: LatentFn | None = None,
    seed: int | None = None,
) -> Rollout:
    """Closed-loop MPC from ``start_state``: re-encode each real observation, apply one action.

    :param model: the world model the planner rolls out (a learned model or a ``StateOracle``)
    :param env: the pixel env (its ``info["state"]`` is the true state)
    :param planner: a :class:`ccmbrl.planning.Planner`
    :param cost: latent cost (e.g. ``QuadraticCost``)
    :param start_state: true start state ``(d,)``
    :param steps: control steps
    :param latent_fn: ``(obs, info) -> (1, n)`` latent; default: ``model``'s encoder mean
    :param seed: seed passed to the env's reset
    :return: the :class:`Rollout`
    """
    if int(steps) <= 0:
        raise ValueError(f"steps={steps} must be a positive number of control steps")
    latent_fn = latent_fn or encoder_latent_fn(model)
    planner.reset()
    obs, info = reset_to_state(env, np.asarray(start_state, dtype=np.float64), seed=seed)
    states, actions, rewards = [np.asarray(info["state"], dtype=np.float64)], [], []
    terminated = False
    for _ in range(int(steps)):
        z = latent_fn(obs, info)
        with torch.no_grad():
            action = np.asarray(planner.plan(model, z, cost, env.action_space))[0]
        obs, reward, terminated, truncated, info = env.step(action)
        states.append(np.asarray(info["state"], dtype=np.float64))
        actions.append(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return Rollout(np.stack(states), np.asarray(actions), np.asarray(rewards), bool(terminated))


def goal_latent(env: gym.Env, goal_state: np.ndarray, latent_fn: LatentFn) -> torch.Tensor:
    """Latent of the goal: ``latent_fn`` of the observation rendered at ``goal_state`` at rest.

    :param env: the pixel env
    :param goal_state: true goal state
    :param latent_fn: as in :func:`run_mpc`
    :return: ``(1, n)``
    """
    obs, info = reset_to_state(env, np.asarray(goal_state, dtype=np.float64))
    return latent_fn(obs, info)


def evaluate_control(
    model: WorldModel,
    env: gym.Env,
    planner: Any,
    protocol: str | Protocol,
    *,
    latent_fn: LatentFn | None = None,
    cost: Any = None,
    n_starts: int | None = None,
    steps: int | None = None,
    state_Q: float | np.ndarray = 1.0,
    state_R: float | np.ndarray = 0.01,
    seed: int = 0,
    progress_bar: bool = False,
) -> dict[str, Any]:
    """MPC cost, return and time-in-goal of a model over a protocol's fixed start states.

    The latent cost is ``QuadraticCost(z_g, Q=protocol.q, R=protocol.r)`` unless ``cost`` is
    given; ``z_g`` is the latent of the goal image (or, for an oracle, of the goal state). An
    episode that terminates early is charged the cost of its last state for the remaining steps
    and counts those steps as outside the goal.

    :param model: world model (or ``StateOracle``) the planner uses
    :param env: pixel env of the protocol's base env
    :param planner: a planner (its horizon should match ``protocol.horizon``)
    :param protocol: a :class:`Protocol` or a key of :data:`PROTOCOLS`
    :param latent_fn: ``(obs, info) -> latent``; default: the model's encoder
    :param cost: latent cost; default built from the protocol
    :param n_starts: start states (default ``protocol.n_starts``)
    :param steps: steps per episode (default ``protocol.steps``)
    :param state_Q: weight of the original-space state cost
    :param state_R: weight of the original-space action cost
    :param seed: seed of the start states
    :param progress_bar: show a tqdm bar over start states
    :return: means ``mpc_cost``, ``return``, ``time_in_goal`` and per-start lists ``*_per_start``
    """
    from ccmbrl.planning import QuadraticCost, goal_state_for

    protocol = get_protocol(protocol)
    base = base_env_id(env)
    if base != protocol.base_id:
        raise ValueError(
            f"protocol {protocol.name!r} is for {protocol.base_id}, but the env wraps {base}: "
            "pick a protocol for this env"
        )
    latent_fn = latent_fn or encoder_latent_fn(model)
    steps = int(steps or protocol.steps)
    goal = np.asarray(goal_state_for(base), dtype=np.float64)
    if cost is None:
        cost = QuadraticCost(goal_latent(env, goal, latent_fn), Q=protocol.q, R=protocol.r)
    angles = ANGLE_INDICES.get(base, ())
    costs, returns, tig = [], [], []
    starts = protocol.start_states(seed, n_starts)
    iterator = starts
    if progress_bar:
        from tqdm.auto import tqdm

        iterator = tqdm(starts, desc=f"MPC {protocol.name}", leave=False)
    for i, start in enumerate(iterator):
        ro = run_mpc(model, env, planner, cost, start, steps, latent_fn=latent_fn, seed=seed + i)
        x, done = ro.states[1:], len(ro.actions)
        u = np.stack([action_vector(env.action_space, a) for a in ro.actions])
        if done < steps:  # absorbing: the last state is paid for until the end
            x = np.concatenate([x, np.repeat(x[-1:], steps - done, 0)])
            u = np.concatenate([u, np.zeros((steps - done, u.shape[1]))])
        costs.append(quadratic_state_cost(x, u, goal, Q=state_Q, R=state_R, angle_indices=angles))
        returns.append(ro.ret)
        tig.append(float(protocol.in_goal(ro.states[1:]).sum()) / steps)
    return {
        "mpc_cost": float(np.mean(costs)),
        "return": float(np.mean(returns)),
        "time_in_goal": float(np.mean(tig)),
        "mpc_cost_per_start": costs,
        "return_per_start": returns,
        "time_in_goal_per_start": tig,
    }


# ---------------------------------------------------------------------------------------------
# Controllability and prediction
# ---------------------------------------------------------------------------------------------
def _encode_means(model: WorldModel, obs: torch.Tensor, batch_size: int = 512) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat(
            [model.encode(obs[i : i + batch_size]).mean for i in range(0, len(obs), batch_size)]
        )


def model_controllability(
    model: WorldModel, dataset: Any, *, max_samples: int = 2048, seed: int = 0
) -> dict[str, float]:
    """Mean ``ln det W`` and mean ``ln λ_min W`` over the latents of a dataset's observations.

    ``W`` is the Gramian of the model's linearisation at ``(z, a)`` with ``z`` the encoder mean
    of ``obs`` and ``a`` the dataset action; values are exact (computed in float64 from ``C``;
    a floor of 1e-30 keeps an uncontrollable pair finite).

    :param model: the world model
    :param dataset: a ``TransitionDataset`` (``obs``, ``action``, ``action_space``)
    :param max_samples: at most this many (seeded random) transitions are used
    :param seed: seed of the subsample
    :return: ``{"log_det_W": ..., "log_min_eig_W": ...}``
    """
    n = len(dataset)
    if n == 0:
        raise ValueError(
            "the dataset is empty: collect transitions before measuring controllability"
        )
    idx = torch.randperm(n, generator=torch.Generator().manual_seed(seed))[:max_samples]
    obs, act = dataset.obs[idx], dataset.action[idx]
    z = _encode_means(model, obs)
    a = to_model_action(dataset.action_space, act).to(z.device)
    A, B = model.linearize(z, a)
    A, B = A.detach().double(), B.detach().double()
    return {
        "log_det_W": float(log_det_gramian(A, B, eps=1e-30).mean()),
        "log_min_eig_W": float(log_min_eig_gramian(A, B, eps=1e-30).mean()),
    }


def state_features(states: np.ndarray, base_id: str | None) -> np.ndarray:
    """True states with each angle replaced by (cos θ, sin θ), so a linear probe can fit them.

    :param states: ``(..., d)``
    :param base_id: base env id (selects the angle indices of :data:`ANGLE_INDICES`)
    :return: ``(..., d + #angles)``
    """
    states = np.asarray(states, dtype=np.float64)
    cols = []
    for i in range(states.shape[-1]):
        if i in ANGLE_INDICES.get(base_id or "", ()):
            cols += [np.cos(states[..., i]), np.sin(states[..., i])]
        else:
            cols.append(states[..., i])
    return np.stack(cols, -1)


@dataclass
class LinearProbe:
    """Least-squares map from latents to state features (:func:`state_features`).

    :param weight: ``(n + 1, k)`` coefficients, bias last
    :param base_id: base env id the features are built for
    """

    weight: np.ndarray
    base_id: str | None = None

    def predict(self, z: torch.Tensor | np.ndarray) -> np.ndarray:
        """State features predicted from latents ``(..., n)``.

        :param z: latents
        :return: ``(..., k)``
        """
        z = np.asarray(torch.as_tensor(z).detach().cpu(), dtype=np.float64)
        return np.concatenate([z, np.ones((*z.shape[:-1], 1))], -1) @ self.weight


def fit_linear_probe(model: WorldModel, dataset: Any, *, max_samples: int = 4096) -> LinearProbe:
    """Fit a :class:`LinearProbe` (least squares, with bias) from encoder means to true states.

    :param model: the world model
    :param dataset: a ``TransitionDataset`` with ``state``
    :param max_samples: at most this many leading transitions are used
    :return: the probe
    """
    if getattr(dataset, "state", None) is None:
        raise ValueError("the dataset has no true states: collect it with ccmbrl.data.collect")
    obs, states = dataset.obs[:max_samples], np.asarray(dataset.state[:max_samples])
    z = _encode_means(model, obs).double().cpu().numpy()
    X = np.concatenate([z, np.ones((len(z), 1))], 1)
    meta = getattr(dataset, "meta", None) or {}
    base = meta.get("base_env_id") or getattr(dataset, "env_id", None)
    Y = state_features(states, base)
    w, *_ = np.linalg.lstsq(X, Y, rcond=None)
    return LinearProbe(w, base)


def rollout_actions(env: gym.Env, n: int, seed: int, kind: str = "random") -> np.ndarray:
    """A fixed action sequence: seeded random actions, or ``"zero"`` (no torque / alternating).

    :param env: env whose action space is used
    :param n: length
    :param seed: seed of the random actions
    :param kind: ``"random"`` or ``"zero"``
    :return: ``(n, ...)`` env actions
    """
    space = env.action_space
    if kind == "zero":
        if isinstance(space, gym.spaces.Discrete):  # alternate left/right: no net push
            return np.array([int(space.start) + (t % 2) for t in range(n)], dtype=np.int64)
        zero = np.clip(np.zeros(space.shape, dtype=space.dtype), space.low, space.high)
        return np.stack([zero] * n)
    if kind != "random":
        raise ValueError(f"kind={kind!r} is not an action sequence kind: use 'random' or 'zero'")
    sp = copy.deepcopy(space)  # a private copy: seeding it leaves the env's space untouched
    sp.seed(seed)
    return np.stack([np.asarray(sp.sample()) for _ in range(n)])


def true_trajectory(
    env: gym.Env,
    start_state: np.ndarray,
    actions: np.ndarray,
    *,
    seed: int | None = None,
    ignore_termination: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Observations and true states of the env driven open loop from ``start_state``.

    Stops early when the env truncates, or terminates unless ``ignore_termination`` (the physics
    of Gymnasium's classic-control envs keep integrating past termination; used for the
    cart-pole strip, whose start at π/10 lies beyond CartPole-v1's 12° limit).

    :param env: the pixel env
    :param start_state: true start state
    :param actions: env actions ``(k, ...)``
    :param seed: reset seed
    :param ignore_termination: keep stepping after ``terminated``
    :return: ``obs (T + 1, F, H, W)`` and ``states (T + 1, d)``, ``T ≤ k``
    """
    obs, info = reset_to_state(env, np.asarray(start_state, dtype=np.float64), seed=seed)
    all_obs, all_states = [obs], [np.asarray(info["state"])]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium warns once about stepping a terminated env
        for a in actions:
            obs, _, terminated, truncated, info = env.step(a)
            all_obs.append(obs)
            all_states.append(np.asarray(info["state"]))
            if truncated or (terminated and not ignore_termination):
                break
    return np.stack(all_obs), np.stack(all_states)


def open_loop_latents(model: WorldModel, obs0: np.ndarray, actions: np.ndarray, space: gym.Space):
    """Latents ``z_0 … z_k`` predicted open loop: ``z_0`` encoded, then ``z_{t+1} = f(z_t, a_t)``.

    :param model: the world model
    :param obs0: first observation ``(F, H, W)``
    :param actions: env actions ``(k, ...)``
    :param space: the env's action space
    :return: ``(k + 1, n)`` tensor
    """
    with torch.no_grad():
        z = model.encode(torch.as_tensor(obs0).unsqueeze(0)).mean
        a = to_model_action(space, actions, device=z.device)
        zs = [z]
        for t in range(len(actions)):
            zs.append(model.transition(zs[-1], a[t : t + 1]))
        return torch.cat(zs)


def prediction_error(
    model: WorldModel,
    env: gym.Env,
    *,
    k_max: int = 20,
    n_trajectories: int = 32,
    probe: LinearProbe | None = None,
    seed: int = 0,
) -> dict[str, float]:
    """k-step open-loop prediction error for k = 1 … ``k_max``.

    Start states come from the env's state sampler (seeded), actions are seeded random actions.
    ``pred_error_k`` is the mean per-pixel binary cross-entropy of the decoded ``z_k`` against
    the true observation; ``pred_state_error_k`` (with a ``probe``) the RMS error of the probe's
    state features (:func:`state_features`) of ``z_k`` against the true state. Trajectories that
    terminate early contribute only the steps they reach.

    :param model: the world model
    :param env: its pixel env
    :param k_max: longest prediction
    :param n_trajectories: number of trajectories
    :param probe: a :class:`LinearProbe` fitted on this model
    :param seed: seed of start states and actions
    :return: ``{"pred_error_1": …, …, "pred_state_error_1": …, …}``
    """
    from ccmbrl.envs import get_state_sampler

    base = base_env_id(env)
    rng = np.random.default_rng(seed)
    starts = get_state_sampler(base)(rng, n_trajectories)
    bce = [[] for _ in range(k_max)]
    serr = [[] for _ in range(k_max)]
    for i, start in enumerate(starts):
        acts = rollout_actions(env, k_max, seed + 1000 + i)
        obs, states = true_trajectory(env, start, acts, seed=seed + i)
        T = len(obs) - 1
        if T == 0:
            continue
        zs = open_loop_latents(model, obs[0], acts[:T], env.action_space)
        with torch.no_grad():
            # a diverged open-loop prediction (inf/NaN latents) counts as an uninformative 0.5
            p = torch.nan_to_num(model.decode(zs[1:]).double(), nan=0.5).clamp(1e-6, 1 - 1e-6)
        target = torch.as_tensor(obs[1:], dtype=torch.float64) / 255.0
        per_step = torch.nn.functional.binary_cross_entropy(p, target, reduction="none")
        per_step = per_step.flatten(1).mean(1)
        if probe is not None:
            feat_err = probe.predict(zs[1:]) - state_features(states[1:], base)
            rms = np.sqrt(np.mean(feat_err**2, -1))
        for k in range(T):
            bce[k].append(float(per_step[k]))
            if probe is not None:
                serr[k].append(float(rms[k]))
    out = {f"pred_error_{k + 1}": float(np.mean(v)) if v else math.nan for k, v in enumerate(bce)}
    serr = [[e for e in v if math.isfinite(e)] for v in serr]  # diverged latents are left out
    if probe is not None:
        out.update(
            {
                f"pred_state_error_{k + 1}": float(np.mean(v)) if v else math.nan
                for k, v in enumerate(serr)
            }
        )
    return out


def prediction_strip(
    env: gym.Env,
    models: Mapping[str, WorldModel],
    path: str | os.PathLike,
    *,
    start_state: np.ndarray | None = None,
    rows: Sequence[int] = (0, 2, 7, 8, 9),
    actions: str = "zero",
    title: str | None = None,
) -> Path:
    """Write the paper's prediction strip (figures 3–4) as a PNG grid.

    Column "true" is the env's own trajectory; each further column a model's open-loop prediction
    (decoded, current frame) from the same first observation and actions. Rows are the time steps
    ``rows``. Default start: :data:`STRIP_STARTS` for the base env.

    :param env: the pixel env
    :param models: column label → model, e.g. ``{"β = 0.5": m1, "β = 0": m0}``
    :param path: PNG file to write (atomically)
    :param start_state: true start state (default :data:`STRIP_STARTS`)
    :param rows: time steps shown
    :param actions: ``"zero"`` (passive dynamics) or ``"random"``
    :param title: figure title
    :return: the path written
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = base_env_id(env)
    if start_state is None:
        if base not in STRIP_STARTS:
            raise ValueError(f"no default strip start for {base}: pass start_state=")
        start_state = np.asarray(STRIP_STARTS[base])
    k = max(rows)
    acts = rollout_actions(env, k, seed=0, kind=actions)
    obs, _ = true_trajectory(env, start_state, acts, ignore_termination=True)
    if len(obs) <= k:
        raise ValueError(
            f"the env ended after {len(obs) - 1} steps, before row t{k}: pick earlier rows "
            "or a start state that does not terminate"
        )
    columns = {"true": obs[:, -1].astype(np.float64) / 255.0}
    for label, model in models.items():
        zs = open_loop_latents(model, obs[0], acts, env.action_space)
        with torch.no_grad():
            columns[label] = model.decode(zs)[:, -1].cpu().numpy()
    fig, axes = plt.subplots(
        len(rows), len(columns), figsize=(1.6 * len(columns), 1.6 * len(rows)), squeeze=False
    )
    # observations are dark objects on white: reversed maps keep the background white
    cmaps = ["gray", "Reds_r", "Blues_r", "Greens_r", "Purples_r"]
    for c, (label, frames) in enumerate(columns.items()):
        for r, t in enumerate(rows):
            ax = axes[r][c]
            ax.imshow(frames[t], cmap=cmaps[c % len(cmaps)], vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(label, fontsize=9)
            if c == 0:
                ax.set_ylabel(f"t{t}", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure atomically (temporary file, then rename) and close it.

    :param fig: the figure
    :param path: destination (PNG)
    :param dpi: resolution
    :return: the path written
    """
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        plt.close(fig)
    return path
