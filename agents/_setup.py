"""How :class:`~ccmbrl.agents.MPCAgent` is set up: which world model its ``policy`` argument
names, the checks of its arguments, the facts it reads from a copy of its env (base id, default
horizon, goal image), its world model, policy and first plan (:func:`setup_model`, the body of
``MPCAgent._setup_model``); the replay buffer is built by :mod:`ccmbrl.agents.buffer`."""

from __future__ import annotations

import dataclasses
import numbers
import os
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from ccmbrl.agents.buffer import attach_replay_buffer
from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.envs import base_env_id, reset_to_state
from ccmbrl.losses import ControllabilityLoss, check_beta
from ccmbrl.models import MODELS, default_model_name
from ccmbrl.models.base import WorldModel
from ccmbrl.planning.horizon import DEFAULT_HORIZON, check_horizon, resolve_horizon
from ccmbrl.planning.objectives import check_cost_weight
from ccmbrl.tasks import TASKS
from ccmbrl.training import check_dataset_env


def resolve_policy(policy: Any) -> tuple[type[BasePolicy], type[WorldModel] | None, Any]:
    """``policy`` argument -> (policy class, world-model class, world-model instance or None)."""
    if isinstance(policy, WorldModel):
        return MPCPolicy, type(policy), policy
    if isinstance(policy, type) and issubclass(policy, WorldModel):
        return MPCPolicy, policy, None
    if isinstance(policy, type) and issubclass(policy, MPCPolicy):
        return policy, None, None  # SB3's load() path: the world model comes from the saved data
    if isinstance(policy, str):
        if policy in ("MPCPolicy", "auto"):
            return MPCPolicy, None, None  # "auto": chosen from the observation space at setup
        by_lower = {name.lower(): cls for name, cls in MODELS.items()}
        if policy.lower() in by_lower:
            return MPCPolicy, by_lower[policy.lower()], None
        raise ValueError(
            f"policy={policy!r} is not a known world model: use one of {sorted(MODELS)}, "
            "a WorldModel subclass, or a WorldModel instance"
        )
    raise TypeError(
        f"policy={policy!r} is not supported: pass a world-model name ({sorted(MODELS)}), "
        "a WorldModel subclass, or a WorldModel instance"
    )


def probe_env(env: VecEnv) -> tuple[gym.Env, bool]:
    """A single env like the VecEnv's first one: a fresh copy from its spec when there is one.

    :return: ``(env, is_copy)``; a copy must be closed by the caller
    """
    spec = env.get_attr("spec", indices=[0])[0]
    if spec is not None:
        # Monitor and other wrappers without recorded arguments cannot be re-made: drop them
        for candidate in (spec, dataclasses.replace(spec, additional_wrappers=())):
            try:
                copy = gym.make(candidate)
            except (ValueError, TypeError, gym.error.Error):
                continue
            if copy.observation_space == env.observation_space:
                return copy, True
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
        return inner.envs[0], False
    raise ValueError(
        f"cannot build a copy of the envs of {type(inner).__name__}: they have no re-makeable "
        "spec and live in other processes; register the env with gymnasium.register and pass "
        "its id, or wrap it in a DummyVecEnv"
    )


# -- arguments ---------------------------------------------------------------------------------
def _is_real(value: Any) -> bool:
    """Whether ``value`` is a real number of any type (``float``, ``np.float32``, …), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def check_arguments(
    *,
    beta: Any,
    learning_starts: Any,
    train_freq: Any,
    n_epochs: Any,
    batch_size: Any,
    buffer_size: Any,
    horizon: Any,
    goal_state: Any,
    learning_rate: Any = None,
    tensorboard_log: Any = None,
    cost_Q: Any = 1.0,
    cost_R: Any = 0.01,
) -> None:
    """Refuse ``MPCAgent`` arguments out of range, with the fix in the message.

    ``MPCAgent.load`` builds the agent through the constructor, so a saved agent's arguments
    pass these checks too.

    :param beta: controllability weight (a finite number >= 0)
    :param learning_starts: random-action steps (an integer >= 0)
    :param train_freq: env steps between refits (an integer >= 1)
    :param n_epochs: epochs per refit (an integer >= 1, or ``None``)
    :param batch_size: minibatch size (an integer >= 1, or ``None``)
    :param buffer_size: replay buffer capacity (an integer >= 1)
    :param horizon: planning horizon (a whole number >= 1, or ``None``)
    :param goal_state: true state to steer to (a 1-D finite array, or ``None``)
    :param learning_rate: a finite number > 0, a schedule (a callable of the progress
        remaining), or ``None`` (the model's recipe)
    :param tensorboard_log: log root folder (a ``str`` or ``os.PathLike``), or ``None``
    :param cost_Q: latent weight of the quadratic cost (finite, positive semi-definite)
    :param cost_R: action weight of the quadratic cost (finite, positive semi-definite)
    """
    check_beta(beta)
    check_cost_weight(cost_Q, "cost_Q")
    check_cost_weight(cost_R, "cost_R")
    if not (
        learning_rate is None
        or callable(learning_rate)
        or (_is_real(learning_rate) and np.isfinite(learning_rate) and learning_rate > 0)
    ):
        raise ValueError(
            f"learning_rate={learning_rate!r} must be a finite number > 0 (e.g. 1e-3), a "
            "schedule (a callable of the progress remaining), or None for the model's recipe"
        )
    if tensorboard_log is not None and not isinstance(tensorboard_log, (str, os.PathLike)):
        raise ValueError(
            f"tensorboard_log={tensorboard_log!r} must be a folder path (a str such as 'runs'), "
            "or None for no TensorBoard log"
        )
    for name, value, low in (
        ("learning_starts", learning_starts, 0),
        ("train_freq", train_freq, 1),
        ("n_epochs", 1 if n_epochs is None else n_epochs, 1),
        ("batch_size", 1 if batch_size is None else batch_size, 1),
        ("buffer_size", buffer_size, 1),
    ):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name}={value!r} must be an integer >= {low}")
    if horizon is not None:
        check_horizon(horizon)
    if goal_state is not None:
        goal = np.asarray(goal_state)
        if goal.dtype.kind not in "biuf" or goal.ndim != 1 or not np.isfinite(goal).all():
            raise ValueError(
                f"goal_state={goal_state!r} must be a 1-D array of finite numbers shaped like "
                "info['state'] (e.g. [0.0, 0.0] for the pendulum upright at rest)"
            )


def with_controllability(beta: Any, plugins: Sequence[Any] | None) -> list[Any]:
    """The agent's loss plugins: ``plugins`` plus a ``ControllabilityLoss(beta)`` unless they
    have one (then ``beta`` must be 0).

    :param beta: controllability weight
    :param plugins: the user's plugins
    :return: a new list of plugins
    """
    plugins = list(plugins or [])
    has_controllability = any(isinstance(p, ControllabilityLoss) for p in plugins)
    beta = check_beta(beta)
    if has_controllability and beta > 0:
        raise ValueError(
            f"beta={beta} and a ControllabilityLoss in plugins both set the regulariser: "
            "pass one of them"
        )
    if not has_controllability:
        # beta = 0 still logs controllability/* (measured without gradients)
        plugins.append(ControllabilityLoss(beta=beta))
    return plugins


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


# -- the env's facts ---------------------------------------------------------------------------
@dataclasses.dataclass
class EnvFacts:
    """What the agent reads from its env: the base env, the horizon and (maybe) the goal."""

    #: Gymnasium id of the base env (e.g. ``"Pendulum-v1"``)
    base_env_id: str
    #: planning horizon in steps (the given one, else the task's default)
    horizon: int
    #: the true state to steer to (``None`` unless a goal was needed)
    goal_state: np.ndarray | None
    #: the pixel env's observation of ``goal_state`` (``None`` unless a goal was needed)
    goal_obs: np.ndarray | None


def env_facts(
    probe: gym.Env,
    *,
    horizon: int | None,
    goal_state: np.ndarray | None,
    need_goal: bool,
    seed: int | None,
    obs_dtype: Any,
) -> EnvFacts:
    """Base id, default horizon and (for the quadratic objective) the goal observation of an env.

    :param probe: a single env like the agent's (:func:`probe_env`); it is reset to the goal
    :param horizon: the user's horizon, or ``None`` for the task's default
    :param goal_state: the user's goal state, or ``None`` for the task's
    :param need_goal: also render the goal observation
    :param seed: seed of the reset to the goal
    :param obs_dtype: dtype of the goal observation (the agent's observation space's)
    :return: the facts
    """
    base = base_env_id(probe)
    task = TASKS.get(base)
    default_goal = None if task is None else task.goal()
    horizon = resolve_horizon(probe, horizon)  # the task's look-ahead at the env's dt
    if not need_goal:
        return EnvFacts(base, horizon, goal_state, None)
    if goal_state is None:
        if default_goal is None:
            raise ValueError(
                f"no default goal state for {base!r}: pass goal_state=<the "
                "true state to steer to> (shaped like info['state'])"
            )
        goal_state = np.asarray(default_goal, dtype=np.float64)
    try:
        obs, _ = reset_to_state(probe, goal_state, seed=seed)
    except TypeError as err:
        raise ValueError(
            f"objective='quadratic' needs a goal observation, which only a pixel env can "
            f"render ({err}): use objective='return' with a reward-head model (e.g. "
            "'MLP') on a state env"
        ) from err
    return EnvFacts(base, horizon, goal_state, np.asarray(obs, dtype=obs_dtype).copy())


def env_base_id(env: Any) -> str | None:
    """The base Gymnasium id under an env, VecEnv or env id (``None`` when it cannot be told).

    :param env: a Gymnasium env, an SB3 VecEnv or an env id
    :return: e.g. ``"Pendulum-v1"``
    """
    try:
        if isinstance(env, str):
            return base_env_id(env) if env in gym.registry else None
        if isinstance(env, VecEnv):
            try:
                found = env.get_attr("base_env_id", indices=[0])[0]
            except AttributeError:
                found = None
            if found is None:
                spec = env.get_attr("spec", indices=[0])[0]
                found = None if spec is None else spec.kwargs.get("base_env_id") or spec.id
            return found
        if isinstance(env, gym.Env):
            return base_env_id(env)
    except (gym.error.Error, ValueError, TypeError, AttributeError, IndexError):
        return None
    return None


def read_env_facts(agent: Any, need_goal: bool) -> None:
    """Set the agent's base id, horizon and (when ``need_goal``) goal from a copy of its env.

    :param agent: the agent (its ``env``, ``horizon``, ``goal_state``, ``seed`` and observation
        space are read; ``base_env_id``, ``horizon`` and maybe ``goal_state`` / ``goal_obs`` set)
    :param need_goal: also render the goal observation (the quadratic objective)
    """
    probe, is_copy = probe_env(agent.env)
    try:
        facts = env_facts(
            probe,
            horizon=agent.horizon,
            goal_state=agent.goal_state,
            need_goal=need_goal,
            seed=agent.seed,
            obs_dtype=agent.observation_space.dtype,
        )
    finally:
        if is_copy:
            probe.close()
        else:
            agent._last_obs = None  # the training env itself was moved: reset before learning
    agent.base_env_id, agent.horizon = facts.base_env_id, facts.horizon
    if need_goal:
        agent.goal_state, agent.goal_obs = facts.goal_state, facts.goal_obs


# -- world model, policy and buffer ------------------------------------------------------------
def check_planner(policy: MPCPolicy, planner: str, action_space: spaces.Space) -> None:
    """Run the planner once from the goal latent so an unsupported action space fails here,
    clearly. A sampling planner optimises a constant cost (its search and the action codec are
    what can fail, and the model's rollout would cost most of a load); a planner that needs the
    model's derivatives (iLQR) plans on the model.

    :param policy: the agent's policy (world model, planner, cost)
    :param planner: the planner's name, for the message
    :param action_space: the env's action space
    """
    cost = policy.cost  # outside the try: a bad cost_Q / cost_R is the cost's error
    controller, optimizer = policy.controller, policy.planner
    env = controller.model_env
    z = env.check_latents(policy.goal_latent.unsqueeze(0))
    optimizer.check_size(1, env.latent_dim, env.actions.dim)
    try:
        with torch.no_grad():
            if getattr(optimizer, "needs_dynamics", False):
                env.objective = cost
                problem = env.at(z)
                seq = optimizer.optimize(problem, env.actions, 1, device=z.device, dynamics=problem)
            else:
                seq = optimizer.optimize(
                    lambda a: a.new_zeros(a.shape[:2]), env.actions, 1, device=z.device
                )
            env.from_model(seq[:, 0])
    except (TypeError, ValueError, NotImplementedError) as err:
        raise TypeError(
            f"planner {planner!r} cannot plan for the action space {action_space}: "
            f"{err}. Choose another planner (e.g. 'cem') or env"
        ) from err
    policy.reseed()


def build_world_model(agent: Any) -> WorldModel:
    """The agent's world model: the given instance, one rebuilt from the saved config, or a new
    one for its spaces with its task's defaults and ``policy_kwargs`` (``world_model_config``
    is set).

    :param agent: the agent
    :return: the world model
    """
    if agent.world_model_class is None:
        agent.world_model_class = MODELS[default_model_name(agent.observation_space)]
    if agent._world_model_init is not None:
        model = agent._world_model_init
        agent._world_model_init = None
    elif agent.world_model_config is not None:
        model = agent.world_model_class(**agent.world_model_config)
    else:
        task = TASKS.get(agent.base_env_id) if agent.base_env_id is not None else None
        # the task's facts (termination, latent topology), then the user's arguments
        kwargs = {**agent.world_model_class.task_defaults(task), **agent.policy_kwargs}
        model = agent.world_model_class.for_spaces(
            agent.observation_space, agent.action_space, **kwargs
        )
    agent.world_model_config = model.config()
    return model


def setup_model(agent: Any) -> None:
    """``MPCAgent._setup_model``: the world model, the training arguments its recipe fills in,
    the env's facts, the policy (planner + cost), its first plan and the replay buffer.

    :param agent: the agent (``policy``, ``replay_buffer`` and the unset arguments are set)
    """
    agent.set_random_seed(agent.seed)
    if agent.base_env_id is None and agent.env is not None:
        read_env_facts(agent, need_goal=False)
    model = build_world_model(agent)
    # unset training arguments follow the first stage of the model's recipe (recipe_stages)
    first = model.recipe_stages()[0]
    if agent.learning_rate is None:
        agent.learning_rate = first.lr
    agent.n_epochs = first.epochs if agent.n_epochs is None else agent.n_epochs
    agent.batch_size = first.batch_size if agent.batch_size is None else agent.batch_size
    agent._setup_lr_schedule()
    need_goal = agent.objective == "quadratic" or (
        agent.objective == "auto" and not model.has_reward
    )
    if agent.base_env_id is None or (need_goal and agent.goal_obs is None):
        if agent.env is None:
            raise ValueError("MPCAgent needs an env to read its task facts: pass env=...")
        read_env_facts(agent, need_goal)
    agent.policy = agent.policy_class(
        agent.observation_space,
        agent.action_space,
        agent.lr_schedule,
        world_model=model,
        planner=agent.planner,
        horizon=agent.horizon if agent.horizon is not None else DEFAULT_HORIZON,
        planner_kwargs=agent.planner_kwargs,
        cost_Q=agent.cost_Q,
        cost_R=agent.cost_R,
        goal_obs=agent.goal_obs,
        seed=agent.seed,
        objective=agent.objective,
    )
    agent.policy = agent.policy.to(agent.device)
    # plan once from the goal latent so an unsupported action space fails here, clearly
    check_planner(agent.policy, agent.planner, agent.action_space)
    if agent._seed_dataset is not None:  # e.g. MountainCar data handed to an Acrobot agent
        check_dataset_env(agent._seed_dataset, agent.base_env_id)
    attach_replay_buffer(agent)
