"""MPCPolicy: an SB3 ``BasePolicy`` that acts by planning in a world model's latent space.

The planning itself is :class:`ccmbrl.planning.MPCController`'s (the same controller the
evaluator's ``LatentMPC`` uses); this class adds SB3's API, input checks, and the goal
observation and world model as saved state.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule

from ccmbrl.models.base import WorldModel, space_action_dim
from ccmbrl.planning import (
    DEFAULT_HORIZON,
    OBJECTIVES,
    LatentValue,
    ModelActionSpace,
    MPCController,
    QuadraticCost,
    RewardObjective,
    make_planner,
    resolve_objective,
)
from ccmbrl.planning.value import split_value_kwargs

__all__ = ["OBJECTIVES", "MPCPolicy"]


class MPCPolicy(BasePolicy):
    """Receding-horizon control with a learned world model, behind SB3's ``BasePolicy`` API.

    The world model is the attribute ``world_model`` (a submodule), so its weights are in the
    policy's state dict (``MPCAgent.save`` writes them as the zip's ``world_model.pt``, in the
    model's own checkpoint format); the goal observation is the buffer ``goal_obs``, saved in
    ``policy.pth``. :meth:`_predict` encodes the (uint8, channel-first, not rescaled)
    observations to the encoder mean and plans every env of the batch in one
    :class:`~ccmbrl.planning.MPCController` call (:attr:`controller`) against :attr:`cost`,
    returning each first action.

    A recurrent world model (``world_model.is_recurrent``, e.g. an RSSM) is filtered instead of
    encoded: the controller keeps each env's belief and the action it last returned for it,
    updates the belief with every new observation (``world_model.update(belief, obs,
    previous_action)``), plans from ``world_model.belief_latent(belief)``, and restarts the
    beliefs of the envs whose ``episode_start`` is ``True`` (all of them in :meth:`reseed`). The
    belief lives in the policy, not in ``predict``'s ``state``: call ``predict`` once per env
    step, with ``episode_start``, as SB3's ``evaluate_policy`` and ``MPCAgent.learn`` do.

    ``deterministic`` (of ``predict``, ``evaluate_policy``, ``EvalCallback``): MPC has no action
    distribution to sample from, so it changes nothing; every call returns the first action of the
    plan the planner settles on. Sampling planners (random shooting, CEM, MPPI) draw candidate
    sequences from their own generator, seeded by ``seed`` and reseeded whenever every env starts
    an episode (``episode_start`` all ``True``), so an episode's actions are a function of the
    weights, the observations and the seed, whatever ``deterministic`` says. Exploration in
    ``MPCAgent.learn`` comes from its ``learning_starts`` random steps, not from this flag.

    :param observation_space: the env's observation space
    :param action_space: the env's action space (Box or Discrete, as the planner allows)
    :param lr_schedule: unused (the world model is fitted by ``ccmbrl.training.fit``); accepted so
        the policy can be built the way SB3 builds policies
    :param world_model: the latent dynamics model to plan with
    :param planner: planner name for ``ccmbrl.planning.make_planner`` (``"random"``, ``"cem"``,
        ``"mppi"``, ``"ilqr"``)
    :param horizon: planning horizon in steps
    :param planner_kwargs: extra keyword arguments for the planner (e.g. ``num_samples``)
    :param cost_Q: latent state weight of the quadratic cost (scalar or ``(n, n)`` matrix)
    :param cost_R: action weight of the quadratic cost (scalar or ``(m, m)`` matrix)
    :param goal_obs: observation of the goal state, ``observation_space.shape`` uint8; its encoder
        mean is the goal latent ``z_g``. ``None``: zeros (a placeholder that loading overwrites)
    :param seed: seed of the planner's random generator; ``predict`` reseeds from it when every
        env starts an episode (``None`` reseeds from 0)
    :param objective: ``"return"``: minus the return predicted by the model's reward head
        (:class:`~ccmbrl.planning.RewardObjective`); ``"quadratic"``: the paper's latent
        ``|z − z_g|²`` cost around the goal observation's latent; ``"auto"``: ``"return"`` when
        the model has a reward head, else ``"quadratic"``
    :param terminal_value: plan on the return plus a learned value of the last latent
        (:attr:`value`, a :class:`~ccmbrl.planning.LatentValue`, saved in ``policy.pth``; worth
        0 until ``MPCAgent.train`` fits it); needs the ``"return"`` objective
    :param value_kwargs: the value network's options (:data:`ccmbrl.planning.value.VALUE_NET_KEYS`:
        ``hidden``, ``layers``, ``candidates``, ``head``, ``discount``); ``None``: its defaults
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule | None = None,
        *,
        world_model: WorldModel,
        planner: str = "cem",
        horizon: int = DEFAULT_HORIZON,
        planner_kwargs: dict[str, Any] | None = None,
        cost_Q: float | np.ndarray = 1.0,
        cost_R: float | np.ndarray = 0.01,
        goal_obs: np.ndarray | None = None,
        seed: int | None = None,
        objective: str = "auto",
        terminal_value: bool = False,
        value_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(observation_space, action_space, normalize_images=False)
        if not isinstance(world_model, WorldModel):
            raise TypeError(
                f"world_model={world_model!r} is not a ccmbrl WorldModel: pass e.g. "
                "E2C.for_env(env)"
            )
        if not isinstance(observation_space, spaces.Box):
            raise TypeError(
                f"observation space {observation_space!r} is not supported: MPCPolicy needs a Box "
                "observation space (e.g. a ccmbrl pixel env)"
            )
        if tuple(world_model.obs_shape) != tuple(observation_space.shape):
            raise ValueError(
                f"world model obs_shape {tuple(world_model.obs_shape)} does not match the env's "
                f"observation shape {observation_space.shape}: build the model for this env "
                "(e.g. E2C.for_env(env))"
            )
        if world_model.action_dim != space_action_dim(action_space):
            raise ValueError(
                f"world model action_dim={world_model.action_dim} does not match the env's action "
                f"space {action_space} (model size {space_action_dim(action_space)}): build the "
                "model for this env"
            )
        if not isinstance(horizon, (int, np.integer)) or int(horizon) < 1:
            raise ValueError(f"horizon={horizon!r} must be a positive integer number of steps")
        if not isinstance(objective, str):
            raise TypeError(
                f"objective={objective!r} must be one of {OBJECTIVES} (the policy saves its "
                "objective by name)"
            )
        resolved = resolve_objective(world_model, objective)  # fails here, before anything else
        if not isinstance(terminal_value, bool):
            raise TypeError(f"terminal_value={terminal_value!r} must be True or False")
        if terminal_value and resolved != "return":
            raise ValueError(
                f"terminal_value=True adds a learned value to the 'return' objective, but the "
                f"objective is {resolved!r}: use objective='return' with a reward-head model "
                "(e.g. FrameAE or MLP), or terminal_value=False"
            )
        net_kwargs, fit_kwargs = split_value_kwargs(value_kwargs)
        if fit_kwargs:
            raise ValueError(
                f"value_kwargs has {sorted(fit_kwargs)[0]!r}, an option of the value's fit, not "
                "of its network: give it to MPCAgent(value_kwargs=...), which fits the value"
            )
        self.terminal_value = terminal_value
        self.value_kwargs = net_kwargs
        #: the learned value of a plan's last latent (``terminal_value=True``), else ``None``
        self.value = (
            LatentValue(world_model.latent_dim, ModelActionSpace.of(action_space), **net_kwargs)
            if terminal_value
            else None
        )
        self.world_model = world_model
        self.objective = objective
        self.planner_name = str(planner)
        self.horizon = int(horizon)
        self.planner_kwargs = dict(planner_kwargs or {})
        self.cost_Q = cost_Q
        self.cost_R = cost_R
        self.seed = seed
        if goal_obs is None:
            goal = torch.zeros(observation_space.shape, dtype=torch.uint8)
        else:
            goal = torch.as_tensor(np.asarray(goal_obs, dtype=observation_space.dtype)).clone()
            if tuple(goal.shape) != tuple(observation_space.shape):
                raise ValueError(
                    f"goal_obs of shape {tuple(goal.shape)} is not an observation of shape "
                    f"{observation_space.shape}: render the goal state with the env's renderer"
                )
        self.register_buffer("goal_obs", goal)
        self._goal: torch.Tensor | None = None
        self._goal_key: tuple | None = None
        self._cost: QuadraticCost | None = None
        #: the one MPC controller: model-env + planner + goal latent + warm start
        self.controller = MPCController(
            world_model,
            self._make_planner(),
            action_space,
            objective=objective,
            goal_latent=self._goal_latent,
            cost_Q=cost_Q,
            cost_R=cost_R,
            terminal_value=self.value,
        )

    # -- planner and cost ----------------------------------------------------------------------
    def _make_planner(self) -> Any:
        seed = 0 if self.seed is None else int(self.seed)
        return make_planner(
            self.planner_name, horizon=self.horizon, seed=seed, **self.planner_kwargs
        )

    @property
    def planner(self) -> Any:
        """The planner (the controller's optimiser; it keeps the warm start)."""
        return self.controller.optimizer

    def reseed(self) -> None:
        """Forget every warm start (and a recurrent model's beliefs) and restart the planner's
        generator from its seed."""
        self.controller.reset()

    def _params_key(self) -> tuple:
        # In-place updates (optimiser steps, load_state_dict) bump each tensor's version counter,
        # so this key changes whenever the model's weights or the goal observation change.
        tensors = [*self.world_model.parameters(), *self.world_model.buffers(), self.goal_obs]
        return (str(self.goal_obs.device), *(t._version for t in tensors), *map(id, tensors))

    @property
    def goal_latent(self) -> torch.Tensor:
        """Encoder mean ``z_g`` of :attr:`goal_obs` under the current weights, shape ``(n,)``."""
        return self._goal_latent()

    def _goal_latent(self) -> torch.Tensor:
        # The same tensor while weights and goal are unchanged: the controller rebuilds its
        # quadratic cost only when this returns a new one.
        key = self._params_key()
        if self._goal is None or key != self._goal_key:
            self._goal = self.controller.encode(self.goal_obs.unsqueeze(0))[0].detach()
            self._goal_key = key
        return self._goal

    @property
    def objective_name(self) -> str:
        """The objective in use: ``"return"`` or ``"quadratic"`` (``"auto"`` resolved)."""
        return self.controller.objective_name

    @property
    def cost(self) -> QuadraticCost | RewardObjective:
        """What the planner minimises: the predicted return's negative, or the latent quadratic
        cost around the goal latent (rebuilt whenever the weights change)."""
        cost = self.controller.objective
        if isinstance(cost, QuadraticCost) and self._cost is not cost:
            # kept as the submodule it has always been: saved policies hold its buffers
            # (_cost.goal, _cost.Q, _cost.R), and loading matches state dicts exactly
            self._cost = cost
        return cost

    def set_goal_obs(self, goal_obs: np.ndarray) -> None:
        """Replace the goal observation (the cost follows on the next call).

        :param goal_obs: uint8 observation of the goal state, ``observation_space.shape``
        """
        goal = torch.as_tensor(np.asarray(goal_obs, dtype=self.observation_space.dtype))
        if tuple(goal.shape) != tuple(self.observation_space.shape):
            raise ValueError(
                f"goal_obs of shape {tuple(goal.shape)} is not an observation of shape "
                f"{self.observation_space.shape}"
            )
        self.goal_obs.copy_(goal.to(self.goal_obs.device))

    def check_can_plan(self) -> None:
        """Plan once from the goal latent, so that an action space the planner cannot handle
        fails here, clearly, and not at the first ``predict``.

        A sampling planner optimises a constant cost (its search and the action codec are what
        can fail, and the model's rollout would cost most of a load); a planner that needs the
        model's derivatives (iLQR) plans on the model. The planner is reseeded afterwards, so
        the check leaves no trace in the actions.
        """
        cost = self.cost  # outside the try: a bad cost_Q / cost_R is the cost's error
        controller, optimizer = self.controller, self.planner
        env = controller.model_env
        z = env.check_latents(self.goal_latent.unsqueeze(0))
        optimizer.check_size(1, env.latent_dim, env.actions.dim)
        try:
            with torch.no_grad():
                if getattr(optimizer, "needs_dynamics", False):
                    env.objective = cost
                    problem = env.at(z)
                    seq = optimizer.optimize(
                        problem, env.actions, 1, device=z.device, dynamics=problem
                    )
                else:
                    seq = optimizer.optimize(
                        lambda a: a.new_zeros(a.shape[:2]), env.actions, 1, device=z.device
                    )
                env.from_model(seq[:, 0])
        except (TypeError, ValueError, NotImplementedError) as err:
            raise TypeError(
                f"planner {self.planner_name!r} cannot plan for the action space "
                f"{self.action_space}: {err}. Choose another planner (e.g. 'cem') or env"
            ) from err
        self.reseed()

    # -- acting --------------------------------------------------------------------------------
    def check_observation(self, observation: Any) -> None:
        """Raise a clear error for observations of the wrong type, dtype, shape, or with NaN.

        :param observation: a single observation ``observation_space.shape`` or a batch
            ``(n_envs, *observation_space.shape)``
        """
        if isinstance(observation, (dict, tuple)):
            return  # SB3's BasePolicy.predict explains the Gym/VecEnv tuple mix-up
        if torch.is_tensor(observation):
            raise TypeError(
                "predict takes the env's numpy observation, not a torch tensor (as every SB3 "
                "policy): pass obs.cpu().numpy()"
            )
        arr = np.asarray(observation)
        if arr.ndim == len(self.observation_space.shape) + 1 and arr.shape[0] == 0:
            raise ValueError(
                f"observation batch of shape {arr.shape} is empty: pass at least one observation"
            )
        space = self.observation_space
        if np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
            raise ValueError(
                "observation contains NaN or inf values: pass the env's observation unchanged "
                f"({space.dtype}, shape {space.shape})"
            )
        if arr.dtype != space.dtype:
            raise TypeError(
                f"observation dtype {arr.dtype} does not match the observation space's "
                f"{space.dtype}: pass the env's raw observation (not divided by 255), "
                f"e.g. obs.astype(np.{space.dtype})"
            )
        if arr.shape != space.shape and arr.shape[1:] != space.shape:
            raise ValueError(
                f"observation shape {arr.shape} is neither the observation space's {space.shape} "
                f"nor a batch (n_envs, {', '.join(map(str, space.shape))}): pass the env's "
                "observation"
            )

    def reset_episodes(self, episode_start: Any, deterministic: bool) -> None:
        """Forget the warm start (and a recurrent model's belief) of envs that start an
        episode; reseed when all of them do.

        After a full reset the action is a function of the parameters, the observation and the
        seed only (the planner's generator restarts from its seed).

        :param episode_start: bool per env (or a single bool), ``None`` for no reset
        :param deterministic: unused (every full reset reseeds)
        """
        self.controller.reset_episodes(episode_start)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict`` with input validation and warm-start resets at episode starts.

        :param observation: one observation or a VecEnv batch
        :param state: unused, returned as is (a recurrent model's belief is kept by
            :attr:`controller`, see the class docstring)
        :param episode_start: bool per env: ``True`` resets that env's warm start and belief
        :param deterministic: accepted for SB3's API; no effect (see the class docstring)
        :return: ``(actions, state)``
        """
        self.check_observation(observation)
        self.reset_episodes(episode_start, deterministic)
        return super().predict(observation, state, episode_start, deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> torch.Tensor:
        """Encode observations ``(B, F, H, W)`` (uint8, not rescaled) and plan the first actions
        (a recurrent model: update each env's belief with them, then plan).

        :param observation: batch of observations as a tensor
        :param deterministic: unused here (see :meth:`predict`); sampling planners draw from
            their own seeded generator
        :return: env actions ``(B, *action_shape)``
        """
        _ = self.cost  # rebuilds the quadratic cost after training, as saved state
        return torch.as_tensor(np.asarray(self.controller.act(observation)))

    def forward(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Same as :meth:`_predict` (SB3 policies are callable).

        :param obs: batch of observations
        :param deterministic: see :meth:`_predict`
        :return: env actions
        """
        return self._predict(obs, deterministic=deterministic)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.pop("normalize_images", None)
        data.update(
            planner=self.planner_name,
            horizon=self.horizon,
            planner_kwargs=self.planner_kwargs,
            cost_Q=self.cost_Q,
            cost_R=self.cost_R,
            seed=self.seed,
            objective=self.objective,
            terminal_value=self.terminal_value,
            value_kwargs=self.value_kwargs,
            world_model=self.world_model,
        )
        return data
