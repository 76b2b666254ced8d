"""The one closed-loop evaluator: any controller on a protocol's fixed start states.

:func:`run_episode` is the only closed-loop loop: the pixel env is put in a start state with
``reset_to_state``, each step the controller (:mod:`ccmbrl.evaluation.controllers`) sees the
*real* observation (and ``info``, whose ``"state"`` is the true state) and its action is applied.
:func:`evaluate_controller` scores the episodes in the original space (MPC cost, return,
time-in-goal); :func:`evaluate_control` is the same for a model and a planner. The CLI, the sweep,
the benchmarks and the examples all score through it, so their numbers agree.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ccmbrl.envs import reset_to_state
from ccmbrl.evaluation.controllers import Controller, LatentFn, LatentMPC, mpc_controller
from ccmbrl.evaluation.protocols import (
    Protocol,
    action_vector,
    check_protocol,
    quadratic_state_cost,
)
from ccmbrl.models.base import WorldModel
from ccmbrl.planning.objectives import check_cost_weight
from ccmbrl.tasks import get_task

__all__ = ["Rollout", "evaluate_control", "evaluate_controller", "run_episode", "run_mpc"]


# ---------------------------------------------------------------------------------------------
# The closed loop and its score
# ---------------------------------------------------------------------------------------------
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


def run_episode(
    controller: Controller,
    env: gym.Env,
    start_state: np.ndarray,
    steps: int,
    *,
    seed: int | None = None,
) -> Rollout:
    """One closed-loop episode from ``start_state``: the controller acts on each real observation.

    :param controller: a :class:`Controller`
    :param env: the pixel env (its ``info["state"]`` is the true state)
    :param start_state: true start state ``(d,)``
    :param steps: control steps (fewer if the env terminates or truncates)
    :param seed: seed of the env's reset and of ``controller.reset``
    :return: the :class:`Rollout`
    """
    if int(steps) <= 0:
        raise ValueError(f"steps={steps} must be a positive number of control steps")
    controller.reset(seed)
    obs, info = reset_to_state(env, np.asarray(start_state, dtype=np.float64), seed=seed)
    states, actions, rewards = [np.asarray(info["state"], dtype=np.float64)], [], []
    terminated = False
    for _ in range(int(steps)):
        action = controller.act(obs, info)
        obs, reward, terminated, truncated, info = env.step(action)
        states.append(np.asarray(info["state"], dtype=np.float64))
        actions.append(action)
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return Rollout(np.stack(states), np.asarray(actions), np.asarray(rewards), bool(terminated))


def episode_returns(
    controller: Controller,
    env: gym.Env,
    n_episodes: int,
    seed: int,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Episode returns of a controller from Gymnasium's own starts (the ``episodes`` protocol).

    Episode ``i`` starts at ``env.reset(seed=seed + i)`` (the controller is reset with the same
    seed) and runs until the env terminates or truncates (its time limit), or ``max_steps``.

    :param controller: a :class:`Controller`
    :param env: the env
    :param n_episodes: episodes
    :param seed: seed of the first episode
    :param max_steps: longest episode (``None``: the env's own end)
    :return: ``return`` (mean), ``return_std``, ``return_per_start``, ``lengths``, ``eval_s``
    """
    if int(n_episodes) <= 0:
        raise ValueError(f"n_episodes={n_episodes} must be a positive number of episodes")
    returns, lengths, t = [], [], time.perf_counter()
    for i in range(n_episodes):
        controller.reset(seed + i)
        obs, info = env.reset(seed=seed + i)
        ret, steps, done = 0.0, 0, False
        while not done:
            obs, reward, terminated, truncated, info = env.step(controller.act(obs, info))
            ret, steps = ret + float(reward), steps + 1
            done = terminated or truncated or (max_steps is not None and steps >= max_steps)
        returns.append(ret)
        lengths.append(steps)
    return {
        "return": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "return_per_start": returns,
        "lengths": lengths,
        "eval_s": time.perf_counter() - t,
    }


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
    """Closed-loop MPC from ``start_state``: :func:`run_episode` of a :class:`LatentMPC`.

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
    controller = LatentMPC(model, planner, cost, env.action_space, latent_fn=latent_fn)
    return run_episode(controller, env, start_state, steps, seed=seed)


def evaluate_controller(
    controller: Controller,
    env: gym.Env,
    protocol: str | Protocol,
    *,
    n_starts: int | None = None,
    steps: int | None = None,
    state_Q: float | np.ndarray = 1.0,
    state_R: float | np.ndarray = 0.01,
    seed: int = 0,
    progress_bar: bool = False,
) -> dict[str, Any]:
    """Original-space cost, return and time-in-goal of a controller over a protocol's starts.

    Start ``i`` is ``protocol.start_states(seed, n_starts)[i]``, run with seed ``seed + i``. An
    episode that terminates early is charged the cost of its last state for the remaining steps
    and counts those steps as outside the goal.

    :param controller: a :class:`Controller`
    :param env: pixel env of the protocol's base env
    :param protocol: a :class:`Protocol` or a key of ``PROTOCOLS``
    :param n_starts: start states (default ``protocol.n_starts``)
    :param steps: steps per episode (default ``protocol.steps``)
    :param state_Q: weight of the original-space state cost
    :param state_R: weight of the original-space action cost
    :param seed: seed of the start states
    :param progress_bar: show a tqdm bar over start states
    :return: means ``mpc_cost``, ``return``, ``time_in_goal`` and per-start lists ``*_per_start``
    """
    check_cost_weight(state_Q, "state_Q")  # before any episode is run
    check_cost_weight(state_R, "state_R")
    protocol = check_protocol(protocol, env)
    task = get_task(protocol.base_id)
    steps = int(steps or protocol.steps)
    goal = task.goal()
    starts = protocol.start_states(seed, n_starts)
    if progress_bar:
        from tqdm.auto import tqdm

        starts = tqdm(starts, desc=f"MPC {protocol.name}", leave=False)
    costs, returns, tig = [], [], []
    for i, start in enumerate(starts):
        ro = run_episode(controller, env, start, steps, seed=seed + i)
        x, done = ro.states[1:], len(ro.actions)
        u = np.stack([action_vector(env.action_space, a) for a in ro.actions])
        if done < steps:  # absorbing: the last state is paid for until the end
            x = np.concatenate([x, np.repeat(x[-1:], steps - done, 0)])
            u = np.concatenate([u, np.zeros((steps - done, u.shape[1]))])
        costs.append(
            quadratic_state_cost(x, u, goal, Q=state_Q, R=state_R, angle_indices=task.angle_indices)
        )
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

    :func:`evaluate_controller` of :func:`mpc_controller`: the latent cost is
    ``QuadraticCost(z_g, Q=protocol.q, R=protocol.r)`` unless ``cost`` is given, ``z_g`` the
    latent of the goal image; a ``StateOracle`` (without ``latent_fn``) plans on its own cost
    (:func:`oracle_cost`).

    :param model: world model (or ``StateOracle``) the planner uses
    :param env: pixel env of the protocol's base env
    :param planner: a planner (its horizon should match the protocol's:
        ``resolve_horizon(env, protocol.horizon)``)
    :param protocol: a :class:`Protocol` or a key of ``PROTOCOLS``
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
    protocol = check_protocol(protocol, env)
    controller = mpc_controller(model, env, planner, protocol, latent_fn=latent_fn, cost=cost)
    return evaluate_controller(
        controller,
        env,
        protocol,
        n_starts=n_starts,
        steps=steps,
        state_Q=state_Q,
        state_R=state_R,
        seed=seed,
        progress_bar=progress_bar,
    )
