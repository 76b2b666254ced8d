"""Controllers: what the closed-loop evaluator (:mod:`ccmbrl.evaluation.control`) drives.

A :class:`Controller` is ``reset(seed)`` at each episode start and ``act(obs, info)`` per step.
Everything that is scored is one:

- :class:`LatentMPC` — :class:`~ccmbrl.planning.MPCController` (a planner on any world model's
  latent) as a controller of one env, built with the protocol's goal-latent cost by
  :func:`mpc_controller`;
- :func:`oracle_controller` — the planner on :class:`~ccmbrl.oracle.StateOracle`, whose latent is
  the true state (the one place the oracle's controller is built);
- :class:`PolicyController` — anything with SB3's ``predict`` (``MPCPolicy``, ``MPCAgent``, PPO);
- :class:`ZeroController` / :class:`RandomController` — the baselines;
- :class:`StateNoiseController` — a state controller that sees the true state through noise:
  how precise must a learned code be for control to work?
- :class:`ValueController` — a learned value's own greedy policy (no planning): how good is
  the value a planner adds at the horizon?
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any, runtime_checkable
from typing import Protocol as TypingProtocol

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.envs import base_env_id, reset_to_state
from ccmbrl.evaluation.protocols import Protocol, check_protocol
from ccmbrl.models.base import WorldModel
from ccmbrl.oracle import StateOracle
from ccmbrl.planning import (
    MPCController,
    Planner,
    QuadraticCost,
    make_planner,
    resolve_horizon,
)
from ccmbrl.tasks import get_task

__all__ = [
    "Controller",
    "LatentMPC",
    "PolicyController",
    "RandomController",
    "StateNoiseController",
    "ValueController",
    "ZeroController",
    "encoder_latent_fn",
    "goal_latent",
    "mpc_controller",
    "oracle_controller",
    "oracle_cost",
    "oracle_latent_fn",
    "zero_action",
]

LatentFn = Callable[[np.ndarray, dict], torch.Tensor]


@runtime_checkable
class Controller(TypingProtocol):
    """What the evaluator drives: ``reset(seed)`` at each episode start, then ``act`` per step."""

    def reset(self, seed: int | None = None) -> None:
        """Start an episode (forget warm starts, reseed).

        :param seed: the episode's seed (controllers without randomness ignore it)
        """
        ...

    def act(self, obs: np.ndarray, info: dict) -> Any:
        """The env action for the current observation.

        :param obs: the env's observation
        :param info: the env's info (``info["state"]``: the true state)
        :return: one env action
        """
        ...


# ---------------------------------------------------------------------------------------------
# Latents of observations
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


def goal_latent(env: gym.Env, goal_state: np.ndarray, latent_fn: LatentFn) -> torch.Tensor:
    """Latent of the goal: ``latent_fn`` of the observation rendered at ``goal_state`` at rest.

    :param env: the pixel env
    :param goal_state: true goal state
    :param latent_fn: as in :class:`LatentMPC`
    :return: ``(1, n)``
    """
    obs, info = reset_to_state(env, np.asarray(goal_state, dtype=np.float64))
    return latent_fn(obs, info)


def oracle_cost(oracle: Any, env: gym.Env, protocol: str | Protocol) -> QuadraticCost:
    """The latent cost of a ``StateOracle`` under ``protocol``: the task's oracle weights times
    ``q`` (:attr:`ccmbrl.tasks.Task.oracle_weights`; unit weights where the task has none).

    :param oracle: a :class:`ccmbrl.planning.StateOracle`
    :param env: its pixel env
    :param protocol: the protocol (its ``q`` and ``r`` scale the cost)
    :return: a ``QuadraticCost``
    """
    protocol, task = check_protocol(protocol, env), get_task(base_env_id(env))
    z_goal = goal_latent(env, task.goal(), oracle_latent_fn(oracle))
    weights = torch.tensor(task.oracle_weights or (1.0,) * z_goal.shape[-1]) * protocol.q
    return QuadraticCost(z_goal, Q=torch.diag(weights), R=protocol.r)


# ---------------------------------------------------------------------------------------------
# Controllers
# ---------------------------------------------------------------------------------------------
class LatentMPC:
    """Receding-horizon MPC in a model's latent space as a :class:`Controller`: the latent of
    the real observation, one :class:`~ccmbrl.planning.MPCController` step, its first action.

    :param model: the dynamics the planner rolls out (a world model or a ``StateOracle``)
    :param planner: a :class:`ccmbrl.planning.Planner`
    :param objective: what the planner minimises: an objective (``QuadraticCost``,
        ``RewardObjective``) or a name the controller resolves (``"auto"``, ``"return"``,
        ``"quadratic"`` with ``goal_latent``)
    :param action_space: the env's action space
    :param latent_fn: ``(obs, info) -> (1, n)`` latent; default: ``model``'s encoder mean, or
        for a recurrent model (``model.is_recurrent``) its belief, filtered by the controller
        with the action it returned before
    :param goal_latent: the goal latent of ``objective="quadratic"``
    :param cost_Q: latent weight of ``objective="quadratic"``
    :param cost_R: action weight of ``objective="quadratic"``
    """

    def __init__(
        self,
        model: Any,
        planner: Planner,
        objective: Any,
        action_space: gym.Space,
        *,
        latent_fn: LatentFn | None = None,
        goal_latent: torch.Tensor | None = None,
        cost_Q: Any = 1.0,
        cost_R: Any = 0.01,
    ) -> None:
        self.controller = MPCController(
            model,
            planner,
            action_space,
            objective=objective,
            goal_latent=goal_latent,
            cost_Q=cost_Q,
            cost_R=cost_R,
        )
        #: the controller filters the model's belief (a recurrent model, no ``latent_fn``)
        self.filters = latent_fn is None and self.controller.recurrent
        self.latent_fn = latent_fn or encoder_latent_fn(model)

    @property
    def model(self) -> Any:
        """The dynamics planned with."""
        return self.controller.model

    @property
    def planner(self) -> Planner:
        """The optimiser (it keeps the warm start)."""
        return self.controller.optimizer

    @property
    def objective(self) -> Any:
        """What the planner minimises."""
        return self.controller.objective

    @property
    def action_space(self) -> gym.Space:
        """The env's action space."""
        return self.controller.action_space

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start and restart the planner's generator from *its own* seed, so an
        episode's actions depend on the model, the start and the planner's seed only.

        :param seed: unused (see above)
        """
        self.controller.reset()

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        """The first action of the plan from the observation's latent.

        :param obs: observation
        :param info: info (the oracle's latent is ``info["state"]``)
        :return: env action
        """
        if self.filters:
            return self.controller.act(torch.as_tensor(obs).unsqueeze(0))[0]
        return self.controller.plan(self.latent_fn(obs, info))[0]


class ValueController:
    """The greedy policy of a learned value (:class:`~ccmbrl.planning.LatentValue`): at every
    step the candidate action of the highest Q at the observation's latent, no model rollout.

    :param model: the world model whose latents the value was fitted on (its encoder)
    :param value: the fitted value
    :param action_space: the env's action space
    :param latent_fn: ``(obs, info) -> (1, n)`` latent; default ``model``'s encoder mean
    """

    def __init__(
        self,
        model: Any,
        value: Any,
        action_space: gym.Space,
        *,
        latent_fn: LatentFn | None = None,
    ) -> None:
        if not callable(getattr(value, "best_action", None)):
            raise TypeError(
                f"value={value!r} has no best_action(z): pass a LatentValue "
                "(ccmbrl.planning.fit_value)"
            )
        self.value, self.action_space = value, action_space
        self.latent_fn = latent_fn or encoder_latent_fn(model)

    def reset(self, seed: int | None = None) -> None:
        """Nothing to reset (the policy is a function of the latent).

        :param seed: unused
        """

    def act(self, obs: np.ndarray, info: dict) -> Any:
        """The value's best candidate action at the observation's latent.

        :param obs: observation
        :param info: info (a state model's latent reads ``info["state"]``)
        :return: env action
        """
        from ccmbrl.models import from_model_action

        with torch.no_grad():
            a = self.value.best_action(self.latent_fn(obs, info).float())
        return from_model_action(self.action_space, a)[0]


class PolicyController:
    """Anything with SB3's ``predict`` (``MPCPolicy``, ``MPCAgent``, ``PPO``, ...) as a controller.

    The first step of each episode passes ``episode_start=[True]`` (``MPCPolicy`` then forgets its
    warm start and reseeds its planner).

    :param policy: an object with ``predict(obs, episode_start=..., deterministic=...)``
    :param deterministic: passed to ``predict``
    """

    def __init__(self, policy: Any, deterministic: bool = True) -> None:
        if not callable(getattr(policy, "predict", None)):
            raise TypeError(
                f"policy={policy!r} has no predict(obs, ...): pass an SB3 policy or algorithm "
                "(e.g. an MPCAgent), or wrap a model with mpc_controller(...)"
            )
        self.policy, self.deterministic = policy, bool(deterministic)
        self._start = True

    def reset(self, seed: int | None = None) -> None:
        """Mark the next step as an episode start.

        :param seed: unused (the policy seeds itself)
        """
        self._start = True

    def act(self, obs: np.ndarray, info: dict) -> Any:
        """The policy's action.

        :param obs: observation
        :param info: unused
        :return: env action
        """
        start = np.array([self._start])
        self._start = False
        action, _ = self.policy.predict(obs, episode_start=start, deterministic=self.deterministic)
        return action


def zero_action(space: gym.Space, t: int = 0) -> Any:
    """The "do nothing" action at step ``t``: zeros (clipped into a Box), or for a Discrete space
    its actions alternated (``start``, ``start + 1``, …): no net push on CartPole.

    :param space: the env's action space
    :param t: the step
    :return: one env action
    """
    if isinstance(space, gym.spaces.Discrete):
        return np.int64(int(space.start) + (t % 2))
    return np.clip(np.zeros(space.shape, dtype=space.dtype), space.low, space.high)


class ZeroController:
    """The zero-action baseline (:func:`zero_action`).

    :param action_space: the env's action space
    """

    def __init__(self, action_space: gym.Space) -> None:
        self.action_space, self._t = action_space, 0

    def reset(self, seed: int | None = None) -> None:
        """Restart the step count (Discrete actions alternate from the first).

        :param seed: unused
        """
        self._t = 0

    def act(self, obs: Any, info: dict) -> Any:
        """:func:`zero_action` at the current step.

        :param obs: unused
        :param info: unused
        :return: env action
        """
        self._t += 1
        return zero_action(self.action_space, self._t - 1)


class RandomController:
    """The random baseline: seeded samples of a private copy of the action space.

    :param action_space: the env's action space (left unseeded: a copy is sampled)
    :param seed: seed used when :meth:`reset` gets none
    """

    def __init__(self, action_space: gym.Space, seed: int = 0) -> None:
        self.action_space, self.seed = action_space, int(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Reseed the sampler.

        :param seed: the episode's seed (default :attr:`seed`)
        """
        self._space = copy.deepcopy(self.action_space)
        self._space.seed(self.seed if seed is None else int(seed))

    def act(self, obs: Any, info: dict) -> Any:
        """A random action.

        :param obs: unused
        :param info: unused
        :return: env action
        """
        return np.asarray(self._space.sample())


class StateNoiseController:
    """Another controller acting on a noisy copy of the true state: ``info["state"] + ε``, with
    ``ε ~ N(0, diag(std²))`` drawn afresh at every step (seeded per episode).

    Why: a pixel code reads each state variable only up to an error (its probe R² < 1). Planning
    on the true dynamics from states with an error of that size says how well a code whose error
    were zero-mean noise of that size could control, which separates "too imprecise" from other
    failures. It is not a bound for a code whose error is a fixed function of the state
    (docs/why-control.md §8: white noise averages out in the closed loop). An error of a probe
    with R² ``ρ`` on a variable of spread ``σ`` is ``std = σ √(1 − ρ)``.

    :param controller: a controller that reads ``info["state"]`` (e.g. :func:`oracle_controller`)
    :param std: the noise's standard deviation per state variable ``(d,)`` (0 where exact)
    :param seed: seed used when :meth:`reset` gets none
    """

    def __init__(self, controller: Any, std: Any, seed: int = 0) -> None:
        std = np.asarray(std, dtype=np.float64)
        if std.ndim != 1 or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ValueError(
                f"std={std.tolist()!r} must be one finite number >= 0 per state variable "
                "(e.g. [0, 0, 0.05, 0.3] for a cart-pole's θ and θ̇ only)"
            )
        self.controller, self.std, self.seed = controller, std, int(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Reseed the noise and reset the inner controller.

        :param seed: the episode's seed (default :attr:`seed`)
        """
        seed = self.seed if seed is None else int(seed)
        self._rng = np.random.default_rng(seed)
        self.controller.reset(seed)

    def act(self, obs: Any, info: dict) -> Any:
        """The inner controller's action for the noisy state.

        :param obs: the env's observation (passed on)
        :param info: the env's info; the inner controller gets a copy with the noisy state
        :return: env action
        """
        state = np.asarray(info["state"], dtype=np.float64)
        if state.shape != self.std.shape:
            raise ValueError(
                f"the state has shape {state.shape} but std has {self.std.shape}: give one "
                "standard deviation per state variable"
            )
        noisy = state + self.std * self._rng.standard_normal(state.shape)
        return self.controller.act(obs, {**info, "state": noisy})


def oracle_controller(
    env: gym.Env,
    protocol: str | Protocol | None,
    planner: str | Planner = "cem",
    *,
    objective: str | Any = "quadratic",
    oracle: StateOracle | None = None,
    **planner_kwargs: Any,
) -> LatentMPC:
    """MPC on the true dynamics: the one place the oracle's controller is built.

    :param env: the pixel env (the oracle copies its physics: dt, masses, limits)
    :param protocol: the protocol (its horizon, ``q`` and ``r``), or ``None`` outside a
        protocol (Gymnasium's episodes): then the objective must not be ``"quadratic"``, and a
        planner name is built with the task's horizon (or ``planner_kwargs["horizon"]``)
    :param planner: a planner, or a planner name (then built with the protocol's horizon as the
        explicit override of :func:`~ccmbrl.planning.resolve_horizon`, ``seed=0`` and
        ``planner_kwargs``, which may override both)
    :param objective: ``"quadratic"`` (:func:`oracle_cost`, the task's oracle weights),
        ``"return"`` (the env's true reward, ``RewardObjective(oracle)``), or an objective
    :param oracle: the ``StateOracle`` to plan with (default ``StateOracle(env=env)``)
    :param planner_kwargs: planner arguments, with a planner name only
    :return: the controller
    """
    if protocol is None and isinstance(objective, str) and objective == "quadratic":
        raise ValueError(
            "oracle_controller(protocol=None) has no goal weights for objective='quadratic': "
            "pass objective='return' (the env's true reward) or a protocol name"
        )
    protocol = None if protocol is None else check_protocol(protocol, env)
    oracle = StateOracle(env=env) if oracle is None else oracle
    if isinstance(planner, str):
        horizon = resolve_horizon(env, None if protocol is None else protocol.horizon)
        planner = make_planner(planner, **{"horizon": horizon, "seed": 0, **planner_kwargs})
    elif planner_kwargs:
        raise TypeError(
            f"planner arguments {sorted(planner_kwargs)} go with a planner name, not a "
            f"{type(planner).__name__} instance: configure the instance itself"
        )
    if objective == "quadratic":  # the task's oracle weights, not the protocol's plain q
        objective = oracle_cost(oracle, env, protocol)
    return LatentMPC(
        oracle, planner, objective, env.action_space, latent_fn=oracle_latent_fn(oracle)
    )


def mpc_controller(
    model: Any,
    env: gym.Env,
    planner: Planner,
    protocol: str | Protocol,
    *,
    latent_fn: LatentFn | None = None,
    cost: Any = None,
) -> LatentMPC:
    """:class:`LatentMPC` of a model on a protocol, with the protocol's default cost.

    The default cost is ``QuadraticCost(z_g, Q=protocol.q, R=protocol.r)`` with ``z_g`` the
    latent of the goal image. A ``StateOracle`` without ``latent_fn`` gets
    :func:`oracle_controller` (its own weights, or ``cost`` when given).

    :param model: a world model (or ``StateOracle``)
    :param env: the pixel env
    :param planner: a planner
    :param protocol: the protocol
    :param latent_fn: ``(obs, info) -> latent``; default: the model's encoder (a recurrent
        model: its belief, filtered with the actions the controller took)
    :param cost: the objective; default built from the protocol
    :return: the controller
    """
    protocol = check_protocol(protocol, env)
    if isinstance(model, StateOracle) and latent_fn is None:
        return oracle_controller(
            env, protocol, planner, objective="quadratic" if cost is None else cost, oracle=model
        )
    # the caller's latent_fn only: with None, LatentMPC filters a recurrent model's belief
    # (its previous action included) instead of encoding each frame afresh
    if cost is not None:
        return LatentMPC(model, planner, cost, env.action_space, latent_fn=latent_fn)
    z_goal = goal_latent(
        env, get_task(protocol.base_id).goal(), latent_fn or encoder_latent_fn(model)
    )
    return LatentMPC(
        model,
        planner,
        "quadratic",
        env.action_space,
        latent_fn=latent_fn,
        goal_latent=z_goal,
        cost_Q=protocol.q,
        cost_R=protocol.r,
    )
