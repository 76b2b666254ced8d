"""MPCAgent: model-based RL (world model refitted on a replay buffer + MPC) as an SB3 algorithm.

The class keeps SB3's protocol (``__init__``, ``_setup_model``, ``learn``, ``train``, ``save`` /
``load``) and builds, saves and restores itself. It asks its helpers for values: the checks of
its arguments (:mod:`ccmbrl.agents._arguments`), its env's facts and goal
(:mod:`ccmbrl.agents.facts`), the zip (:class:`~ccmbrl.agents.archive.AgentArchive`), the
replay buffer's storage (:mod:`ccmbrl.agents.buffer`) and its logger's records
(:mod:`ccmbrl.agents._logging`).
"""

from __future__ import annotations

import collections
import numbers
import os
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import recursive_getattr, recursive_setattr
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import check_for_correct_spaces
from torchrl.data import TensorDictReplayBuffer

from ccmbrl.agents._arguments import check_arguments, resolve_policy, with_controllability
from ccmbrl.agents._logging import (
    ReturnProgressBarCallback,
    dump_logs,
    last_losses,
    warn_if_never_trained,
)
from ccmbrl.agents.archive import WORLD_MODEL_MEMBER, AgentArchive
from ccmbrl.agents.buffer import (
    as_dataset,
    buffer_folder,
    check_buffer_dataset,
    setup_buffer,
    step_transitions,
)
from ccmbrl.agents.exploration import ColoredActionSampler, check_exploration_beta
from ccmbrl.agents.facts import EnvFacts, check_env_id, check_spaces, env_facts, goal_view
from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.data import TransitionDataset
from ccmbrl.models import MODELS, default_model_name, space_action_dim, to_model_action
from ccmbrl.models.base import WorldModel
from ccmbrl.planning import DEFAULT_HORIZON, fit_value
from ccmbrl.planning.value import split_value_kwargs
from ccmbrl.recipes import train_model
from ccmbrl.tasks import TASKS
from ccmbrl.training import check_dataset_env

SelfMPCAgent = TypeVar("SelfMPCAgent", bound="MPCAgent")

#: The first refit waits for this many transitions (one transition has no spread to normalise by).
MIN_FIT_TRANSITIONS = 2

#: ``MPCAgent.__init__`` arguments restored from a zip, and the attribute holding each.
CONSTRUCTOR_ATTRIBUTES = {
    "beta": "beta",
    "planner": "planner",
    "horizon": "horizon",
    "planner_kwargs": "planner_kwargs",
    "objective": "objective",
    "cost_Q": "cost_Q",
    "cost_R": "cost_R",
    "goal_state": "goal_state",
    "learning_rate": "learning_rate",
    "learning_starts": "learning_starts",
    "exploration_beta": "exploration_beta",
    "train_freq": "train_freq",
    "refit_growth": "refit_growth",
    "terminal_value": "terminal_value",
    "value_steps": "value_steps",
    "value_kwargs": "value_kwargs",
    "n_epochs": "n_epochs",
    "batch_size": "batch_size",
    "buffer_size": "buffer_size",
    "policy_kwargs": "policy_kwargs",
    "stats_window_size": "_stats_window_size",
    "tensorboard_log": "tensorboard_log",
    "verbose": "verbose",
    "seed": "seed",
}
#: Non-negative integer counters restored after construction.
_COUNTERS = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_episode_num")
#: Other attributes restored after construction (checked where they are restored).
_STATE = {
    *_COUNTERS,
    "_n_updates",
    "_last_fit_timestep",
    "_last_main_fit_size",
    "_stored_since_main_fit",
    "_current_progress_remaining",
    "start_time",
    "ep_info_buffer",
    "ep_success_buffer",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "_last_prev_actions",
    "world_model_config",
    "goal_obs",
    "base_env_id",
    "n_envs",
}
#: Every name ``load`` accepts as an override (``custom_objects`` or keyword arguments).
_OVERRIDABLE = {
    *CONSTRUCTOR_ATTRIBUTES,
    *CONSTRUCTOR_ATTRIBUTES.values(),
    *_STATE,
    "plugins",
    "world_model_class",
    "policy_class",
    "observation_space",
    "action_space",
}
#: Attributes :meth:`MPCAgent.save` leaves out of ``data`` (SB3's own ``save`` keeps them):
#: ``lr_schedule`` is rebuilt from ``learning_rate``, the world model's class and config are in
#: the zip's ``world_model.pt``.
_NOT_IN_DATA = {"lr_schedule", "world_model_class", "world_model_config"}
#: Pickled entries of old zips a load without unpickling drops: rebuilt, or reset before learning.
_DROPPABLE = {
    "policy_class",
    "lr_schedule",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "_last_prev_actions",
    "ep_info_buffer",
    "ep_success_buffer",
}


def _whole(value: Any, name: str, label: str, low: int = 0) -> int:
    """A saved whole number, checked (the message names the zip and the value)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(
            f"{label}: {name}={value!r} must be a whole number >= {low}: the file is damaged or "
            "was edited; use an intact file written by MPCAgent.save"
        )
    return int(value)


class MPCAgent(BaseAlgorithm):
    """Model-based RL on SB3's API: learn a latent world model from pixels and act by MPC.

    Swap ``PPO`` for ``MPCAgent`` and the rest (``learn``, ``predict``, ``save``/``load``,
    ``evaluate_policy``, callbacks, TensorBoard logs) stays the same. ``learn`` acts randomly for
    ``learning_starts`` steps, then refits the world model with :func:`ccmbrl.training.fit` on the
    replay buffer every ``train_freq`` steps and acts by planning towards the goal state's latent.

    :param policy: the world model: ``"auto"`` (:func:`ccmbrl.models.default_model_name`:
        ``"MLP"`` for state observations, the default pixel model for images), a name from
        ``ccmbrl.models.MODELS`` (``"E2C"``, ``"MLP"``, …), a ``WorldModel`` subclass (built with
        ``for_spaces(observation_space, action_space, **policy_kwargs)``) or an instance
    :param env: the pixel env (a Gymnasium env, its id, or a VecEnv); ``None`` only for loading
    :param beta: controllability weight: shorthand for ``plugins=[ControllabilityLoss(beta)]``
    :param plugins: loss plugins handed to ``fit`` (``beta > 0`` appends a ControllabilityLoss)
    :param planner: planner name: ``"icem"`` (default), ``"mppi"``, ``"cem"``, ``"random"`` or
        ``"ilqr"`` (see ``ccmbrl.planning.PLANNERS`` and docs/planners.md for the measurements)
    :param horizon: planning horizon in steps; ``None``: the task's default for the env's time
        step (:meth:`ccmbrl.tasks.Task.default_horizon`: 2 s ahead for the pendulum)
    :param planner_kwargs: extra planner arguments (e.g. ``dict(num_samples=500, iterations=5)``)
    :param objective: ``"auto"`` (``"return"`` when the world model has a reward head, else
        ``"quadratic"``), ``"return"`` (plan on the predicted env return) or ``"quadratic"``
        (the paper's latent cost ``|z − z_g|²`` around the goal observation's latent)
    :param cost_Q: latent state weight of the quadratic cost (scalar or matrix)
    :param cost_R: action weight of the quadratic cost (scalar or matrix)
    :param goal_state: true state to steer to (quadratic objective only); ``None``: the task's
        ``goal_state`` (pendulum upright at rest, cart-pole centred upright)
    :param learning_rate: world-model learning rate (a float or a schedule of progress
        remaining); ``None``: the model's recipe (:func:`ccmbrl.recipes.recipe`)
    :param learning_starts: random-action steps before the first fit and MPC
    :param exploration_beta: colour of those random actions over time (1/f^β noise,
        :class:`~ccmbrl.agents.exploration.ColoredActionSampler`): 0 is ``action_space.sample()``
        (white), 1 pink (default: on MountainCarContinuous-v0 white random actions never reach
        the flag and the agent never leaves the valley; pink ones do)
    :param train_freq: env steps between refits of the world model
    :param refit_growth: how much the replay buffer must grow before the first (main) stage of
        the model's recipe is refitted again (:meth:`~ccmbrl.models.WorldModel.recipe_stages`:
        the whole model for most models, FrameAE's autoencoder), while the later stages
        (FrameAE's latent dynamics, on the codes of the encoder as it is) are refitted every
        ``train_freq`` steps: the main stage is refitted at the first refit where the buffer has
        taken in ``(refit_growth − 1) ×`` the transitions it held at its last fit (a full buffer
        counts the ones that replaced old ones). 1.0 (default): every refit fits every stage.
        E.g. 1.25 makes the autoencoder's total cost linear in the env steps instead of
        quadratic. The first fit always runs every stage; for a one-stage model a refit whose
        main stage is not due fits nothing (logged as ``train/main_stage_refit`` 0, not counted
        in ``train/n_updates``)
    :param terminal_value: also learn a value of the latent (:func:`ccmbrl.planning.fit_value`,
        on the replay buffer after every refit) and plan on the predicted return plus the value
        of each plan's last latent, so that a reward further away than the horizon counts
        (Acrobot, the mountain cars; docs/why-control.md §7); needs the ``"return"`` objective
    :param value_steps: gradient steps of the value per refit (it continues its weights)
    :param value_kwargs: the value's options: its network's (``hidden``, ``layers``,
        ``candidates``, ``head``, ``discount``) and its fit's (``batch_size``, ``lr``, ``tau``,
        ``bound_targets``), as :func:`ccmbrl.planning.fit_value` names them; ``None``: its
        defaults
    :param n_epochs: epochs over the replay buffer per refit; ``None``: the model's recipe
    :param batch_size: minibatch size of ``fit``; ``None``: the model's recipe
    :param buffer_size: replay buffer capacity in transitions (memory-mapped on disk)
    :param dataset: a ``TransitionDataset`` of offline data that seeds the replay buffer
    :param policy_kwargs: keyword arguments of the world model's constructor (e.g. ``latent_dim``)
    :param stats_window_size: episodes averaged in ``rollout/ep_rew_mean`` and ``ep_len_mean``
    :param tensorboard_log: log root; runs go to ``<tensorboard_log>/MPC_<N>`` (``None``: none)
    :param verbose: 0 silent, 1 the logger's table on stdout, 2 also fit's progress bars
    :param seed: seed of every random source (numpy, torch, env, planner, fit)
    :param device: torch device (``"auto"``: CUDA when available)
    :param _init_setup_model: build the model now (``load`` passes ``False``)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MPCPolicy": MPCPolicy}
    policy: MPCPolicy

    def __init__(
        self,
        policy: str | type[WorldModel] | WorldModel = "auto",
        env: GymEnv | str | None = None,
        *,
        beta: float = 0.0,
        plugins: Sequence[Any] | None = None,
        planner: str = "icem",
        horizon: int | None = None,
        planner_kwargs: dict[str, Any] | None = None,
        objective: str = "auto",
        cost_Q: float | np.ndarray = 1.0,
        cost_R: float | np.ndarray = 0.01,
        goal_state: np.ndarray | None = None,
        learning_rate: float | Schedule | None = None,
        learning_starts: int = 400,
        exploration_beta: float = 1.0,
        train_freq: int = 200,
        refit_growth: float = 1.0,
        terminal_value: bool = False,
        value_steps: int = 2_000,
        value_kwargs: dict[str, Any] | None = None,
        n_epochs: int | None = None,
        batch_size: int | None = None,
        buffer_size: int = 100_000,
        dataset: TransitionDataset | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: torch.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        policy_class, model_class, model_instance = resolve_policy(policy)
        super().__init__(
            policy=policy_class,
            env=env,
            learning_rate=learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
        )
        check_arguments(
            beta=beta,
            learning_starts=learning_starts,
            train_freq=train_freq,
            n_epochs=n_epochs,
            batch_size=batch_size,
            buffer_size=buffer_size,
            horizon=horizon,
            goal_state=goal_state,
            learning_rate=learning_rate,
            tensorboard_log=tensorboard_log,
            cost_Q=cost_Q,
            cost_R=cost_R,
            refit_growth=refit_growth,
            terminal_value=terminal_value,
            value_steps=value_steps,
            value_kwargs=value_kwargs,
        )
        if tensorboard_log is not None:
            self.tensorboard_log = os.fspath(tensorboard_log)  # a str: the zip stores it as JSON
        self.world_model_class = model_class
        self.objective = objective
        self._world_model_init = model_instance
        self.world_model_config: dict[str, Any] | None = None
        self.beta = float(beta)
        self.plugins = with_controllability(beta, plugins)
        self.planner = planner
        self.horizon = horizon
        self.planner_kwargs = dict(planner_kwargs or {})
        self.cost_Q = cost_Q
        self.cost_R = cost_R
        self.goal_state = None if goal_state is None else np.asarray(goal_state, dtype=np.float64)
        self.goal_obs: np.ndarray | None = None
        self.base_env_id: str | None = None
        self.learning_starts = int(learning_starts)
        self.exploration_beta = check_exploration_beta(exploration_beta)
        self._explorer: ColoredActionSampler | None = None
        self.train_freq = int(train_freq)
        self.refit_growth = float(refit_growth)
        self.terminal_value = bool(terminal_value)
        self.value_steps = int(value_steps)
        self.value_kwargs = dict(value_kwargs or {})
        self.n_epochs = None if n_epochs is None else int(n_epochs)
        self.batch_size = None if batch_size is None else int(batch_size)
        self.buffer_size = int(buffer_size)
        self._seed_dataset = dataset
        self._last_fit_timestep: int | None = None
        #: transitions in the replay buffer at the last fit of the recipe's main stage (``None``:
        #: none yet, or a zip written before ``refit_growth``: the next refit fits every stage)
        self._last_main_fit_size: int | None = None
        #: transitions stored in the replay buffer since that fit (a full buffer's included)
        self._stored_since_main_fit = 0
        #: the last epoch's losses of the last refit (``loss``, and ``dynamics_loss`` for a
        #: decoupled model): what the ``learn(progress_bar=True)`` bar shows
        self._last_fit_losses: dict[str, float] = {}
        self.replay_buffer: TensorDictReplayBuffer | None = None

        if self.env is not None:
            check_spaces(self.observation_space, self.action_space)
        if _init_setup_model:
            self._setup_model()

    # -- setup ---------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        """Build the world model, the policy (planner + cost, planned once so an action space
        the planner cannot handle fails here) and the replay buffer.

        The training arguments left at ``None`` follow the first stage of the model's recipe
        (:meth:`~ccmbrl.models.WorldModel.recipe_stages`); the base env, the horizon and, for the
        quadratic objective, the goal come from the env (:func:`~ccmbrl.agents.facts.env_facts`,
        :func:`~ccmbrl.agents.facts.goal_view`) unless a load restored them.
        """
        self.set_random_seed(self.seed)
        facts = None
        if self.base_env_id is None and self.env is not None:
            facts = env_facts(self.env, self.horizon)
            self.base_env_id, self.horizon = facts.base_env_id, facts.horizon
        model = self._build_world_model(facts)
        first = model.recipe_stages()[0]
        if self.learning_rate is None:
            self.learning_rate = first.lr
        self.n_epochs = first.epochs if self.n_epochs is None else self.n_epochs
        self.batch_size = first.batch_size if self.batch_size is None else self.batch_size
        self._setup_lr_schedule()
        need_goal = self.objective == "quadratic" or (
            self.objective == "auto" and not model.has_reward
        )
        if (self.base_env_id is None or (need_goal and self.goal_obs is None)) and self.env is None:
            raise ValueError("MPCAgent needs an env to read its task facts: pass env=...")
        if need_goal and self.goal_obs is None:
            goal = goal_view(
                self.env, self.goal_state, seed=self.seed, obs_dtype=self.observation_space.dtype
            )
            self.goal_state, self.goal_obs = goal.state, goal.obs
            if goal.moved_env:
                self._last_obs = None  # the training env itself was moved: reset before learning
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            world_model=model,
            planner=self.planner,
            horizon=self.horizon if self.horizon is not None else DEFAULT_HORIZON,
            planner_kwargs=self.planner_kwargs,
            cost_Q=self.cost_Q,
            cost_R=self.cost_R,
            goal_obs=self.goal_obs,
            seed=self.seed,
            objective=self.objective,
            terminal_value=self.terminal_value,
            value_kwargs=split_value_kwargs(self.value_kwargs)[0],
        )
        self.policy = self.policy.to(self.device)
        self.policy.check_can_plan()
        if self._seed_dataset is not None:  # e.g. MountainCar data handed to an Acrobot agent
            check_dataset_env(self._seed_dataset, self.base_env_id)
        self._attach_replay_buffer(self._seed_dataset)
        self._seed_dataset = None

    def _build_world_model(self, facts: EnvFacts | None) -> WorldModel:
        """The world model: the given instance (a loaded zip's included), one rebuilt from
        ``world_model_config`` (a zip of format 2), or a new one for the spaces with the task's
        defaults and ``policy_kwargs``; ``world_model_class`` and ``world_model_config`` follow
        it.

        :param facts: the env's facts, when this setup read them
        :return: the world model
        """
        if self.world_model_class is None:
            name = (
                default_model_name(self.observation_space) if facts is None else facts.default_model
            )
            self.world_model_class = MODELS[name]
        if self._world_model_init is not None:
            model, self._world_model_init = self._world_model_init, None
        elif self.world_model_config is not None:
            model = self.world_model_class.from_config(self.world_model_config)
        else:
            task = facts.task if facts is not None else TASKS.get(self.base_env_id or "")
            # the task's facts (termination, latent topology), then the user's arguments
            kwargs = {**self.world_model_class.task_defaults(task), **self.policy_kwargs}
            model = self.world_model_class.for_spaces(
                self.observation_space, self.action_space, **kwargs
            )
        self.world_model_config = model.config()
        return model

    def _attach_replay_buffer(self, dataset: TransitionDataset | None) -> None:
        """A new, memory-mapped replay buffer (seeded with ``dataset``) in place of the old one.

        :param dataset: transitions to copy in first, or ``None``
        """
        previous = getattr(self, "_buffer_cleanup", None)
        self.replay_buffer, self._buffer_dir, self._buffer_cleanup = setup_buffer(
            self,
            self.buffer_size,
            self.batch_size,
            dataset,
            self.observation_space,
            self.action_space,
        )
        if previous is not None:
            previous()  # the previous buffer's memmap folder

    def _store_step(
        self,
        actions: np.ndarray,
        new_obs: np.ndarray,
        rewards: np.ndarray,
        dones: np.ndarray,
        infos: list,
    ) -> None:
        """Add one VecEnv step to the replay buffer (each finished episode with its true last
        observation) and move ``_last_obs`` on.

        :param actions: the actions taken
        :param new_obs: what ``step`` returned
        :param rewards: rewards ``(n_envs,)``
        :param dones: episode ends ``(n_envs,)``
        :param infos: the step's infos
        """
        prev = getattr(self, "_last_prev_actions", None)
        m = space_action_dim(self.action_space)
        if prev is None or prev.shape != (len(dones), m):  # a fresh env: no action before
            prev = np.zeros((len(dones), m), np.float32)
        starts = np.asarray(self._last_episode_starts, dtype=bool).reshape(-1)
        prev = np.where(starts[:, None], 0.0, prev).astype(np.float32)
        step = step_transitions(
            self.observation_space,
            self.action_space,
            self._last_obs,
            actions,
            new_obs,
            rewards,
            dones,
            infos,
            prev,
        )
        self.replay_buffer.extend(step)
        self._stored_since_main_fit += int(step.batch_size[0])
        self._last_obs = new_obs
        self._last_episode_starts = dones
        # what the next obs's transition took before it (its row is zeroed if it starts anew)
        self._last_prev_actions = to_model_action(self.action_space, actions).numpy()

    def buffer_dataset(self) -> TransitionDataset:
        """The replay buffer's content as a ``TransitionDataset`` (memory-mapped views, no copy).

        :return: a dataset of every transition stored so far
        """
        return as_dataset(
            self.replay_buffer, self.observation_space, self.action_space, self.base_env_id
        )

    # -- properties ----------------------------------------------------------------------------
    @property
    def world_model(self) -> WorldModel:
        """The policy's world model (saved as the zip's ``world_model.pt``)."""
        return self.policy.world_model

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_world_model_init",
            "_seed_dataset",
            "_buffer_dir",
            "_buffer_cleanup",
            "_explorer",
            "_last_fit_losses",
        ]

    # -- training ------------------------------------------------------------------------------
    def train(self) -> None:
        """Refit the world model on the whole replay buffer with its recipe
        (:func:`ccmbrl.recipes.train_model`: ``fit`` for ``n_epochs`` epochs, then a decoupled
        model's dynamics refit); with ``refit_growth > 1`` the main stage only where the buffer
        has grown enough since its last fit (:meth:`main_stage_due`), the later stages always.
        """
        main = self.main_stage_due()
        self.logger.record("train/main_stage_refit", int(main))
        model = self.policy.world_model
        if not main and len(model.recipe_stages(refit=True)) == 1:
            self._last_fit_timestep = self.num_timesteps  # nothing due: the next in train_freq
            return
        dataset = self.buffer_dataset()
        lr = float(self.lr_schedule(self._current_progress_remaining))
        self.policy.set_training_mode(True)
        history = train_model(
            model,
            dataset,
            plugins=self.plugins,
            epochs=self.n_epochs,
            batch_size=self.batch_size,
            lr=lr,
            refit=self._n_updates > 0,
            stages="all" if main else "later",
            seed=None if self.seed is None else self.seed + self._n_updates,
            device=str(self.device),
            progress_bar=self.verbose >= 2,
            logger=self.logger,
        )
        self.policy.set_training_mode(False)
        if self.policy.value is not None:  # on the codes of the model as it is now
            _, info = fit_value(
                model,
                dataset,
                steps=self.value_steps,
                seed=None if self.seed is None else self.seed + self._n_updates,
                value=self.policy.value,
                **split_value_kwargs(self.value_kwargs)[1],
            )
            for key, x in info.items():  # train/value_td_loss, train/value_mean, …
                self.logger.record(
                    "train/" + (key if key.startswith("value_") else "value_" + key), x
                )
        # a refit of the later stages only keeps the main stage's last loss
        self._last_fit_losses = {**self._last_fit_losses, **last_losses(history)}
        self._n_updates += 1
        self._last_fit_timestep = self.num_timesteps
        if main:
            self._last_main_fit_size = len(dataset)
            self._stored_since_main_fit = 0
        self.logger.record("train/learning_rate", lr)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("train/buffer_size", len(dataset))

    def main_stage_due(self) -> bool:
        """Whether the next refit fits the main (first) stage of the model's recipe: always for
        ``refit_growth=1.0`` and at the first fit; otherwise once the replay buffer has taken in
        ``(refit_growth − 1) ×`` the transitions it held at the main stage's last fit.

        :return: ``True`` when the main stage is due
        """
        last = self._last_main_fit_size
        if self.refit_growth == 1.0 or self._n_updates == 0 or last is None:
            return True
        # a relative tolerance, so that e.g. 1.1 × 10 transitions is reached at 11
        return last + self._stored_since_main_fit >= self.refit_growth * last * (1 - 1e-9)

    def _should_fit(self) -> bool:
        if self.num_timesteps < self.learning_starts:
            return False
        if len(self.replay_buffer) < MIN_FIT_TRANSITIONS:
            return False
        last = self._last_fit_timestep
        return last is None or self.num_timesteps - last >= self.train_freq

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """SB3's callback setup, with :class:`~ccmbrl.agents._logging.ReturnProgressBarCallback`
        (steps, mean episode return, last refit's loss) as the ``progress_bar=True`` bar.

        :param callback: callback(s) of ``learn``
        :param progress_bar: add the progress bar
        :return: one callback calling them all
        """
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, ReturnProgressBarCallback()])
        callback.init_callback(self)
        return callback

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        if self.env is None:
            raise ValueError("MPCAgent has no env to learn from: pass env=... or call set_env(env)")
        if reset_num_timesteps:
            self._last_fit_timestep = None
        return super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )

    def learn(
        self: SelfMPCAgent,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MPC",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMPCAgent:
        """Collect experience and refit the world model, following SB3's ``learn`` protocol.

        With several envs (a VecEnv), every step stores one transition per env, in the VecEnv's
        order, and ``total_timesteps``, ``learning_starts`` and ``train_freq`` count transitions
        summed over the envs (SB3's off-policy algorithms count ``train_freq`` in VecEnv steps),
        so a refit sees the same amount of new data whatever the number of envs.

        :param total_timesteps: env steps to take (summed over the VecEnv's envs)
        :param callback: SB3 callback(s) (``EvalCallback``, ``CheckpointCallback``, …)
        :param log_interval: dump the logs every ``log_interval`` episodes
        :param tb_log_name: run folder name prefix: ``<tensorboard_log>/<tb_log_name>_<N>``
        :param reset_num_timesteps: start the step count (and a new run folder) from zero
        :param progress_bar: show SB3's tqdm/rich progress bar over the env steps, with the mean
            episode return and the last refit's loss in its postfix
            (:class:`~ccmbrl.agents._logging.ReturnProgressBarCallback`)
        :return: the trained agent
        """
        if (
            isinstance(total_timesteps, (bool, np.bool_))
            or not isinstance(total_timesteps, numbers.Real)
            or not float(total_timesteps).is_integer()
            or total_timesteps < 0
        ):
            raise ValueError(
                f"total_timesteps={total_timesteps!r} must be a whole number of env steps >= 0 "
                "(e.g. learn(total_timesteps=10_000))"
            )
        total_timesteps, callback = self._setup_learn(
            int(total_timesteps), callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        warn_if_never_trained(total_timesteps, self.learning_starts)
        callback.on_training_start(locals(), globals())
        env = self.env
        assert env is not None and self._last_obs is not None
        rollout_open = False
        while self.num_timesteps < total_timesteps:
            if self._should_fit():
                if rollout_open:
                    callback.on_rollout_end()
                    rollout_open = False
                self.train()
            if not rollout_open:
                callback.on_rollout_start()
                rollout_open = True

            if self.num_timesteps < self.learning_starts:
                if self._explorer is None or self._explorer.n_envs != env.num_envs:
                    self._explorer = ColoredActionSampler(
                        self.action_space, self.exploration_beta, env.num_envs, self.seed
                    )
                actions = self._explorer.sample()
            else:
                controller = self.policy.controller
                prev = getattr(self, "_last_prev_actions", None)
                if controller.recurrent and controller.belief is None and prev is not None:
                    # the episodes are under way (random steps, or a refit, came before): the
                    # belief starts from the action last taken, not from zeros; the rows whose
                    # episode starts now are reset to zeros by predict's episode_start
                    controller.take_over(prev)
                actions, _ = self.predict(
                    self._last_obs, episode_start=self._last_episode_starts, deterministic=False
                )
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            # the step is stored before the callbacks run, so a CheckpointCallback zip and
            # buffer at num_timesteps=n hold the n transitions taken so far (resumable as is)
            self._update_info_buffer(infos, dones)
            self._store_step(actions, new_obs, rewards, dones, infos)
            self._update_current_progress_remaining(self.num_timesteps, self._total_timesteps)
            for done in dones:
                if done:
                    self._episode_num += 1
                    if log_interval is not None and self._episode_num % log_interval == 0:
                        self.dump_logs()
            callback.update_locals(locals())
            if not callback.on_step():
                break
        if rollout_open:
            callback.on_rollout_end()
        callback.on_training_end()
        return self

    def dump_logs(self) -> None:
        """Write the logger's records at ``num_timesteps`` (SB3's off-policy keys)."""
        dump_logs(self)

    # -- env handling --------------------------------------------------------------------------
    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """Set a new env with the same spaces and base env (SB3's ``set_env``, clearer errors).

        :param env: the new env; its base env (e.g. ``Pendulum-v1``) must be the agent's
        :param force_reset: reset it before the next ``learn``
        """
        spaces_of = (getattr(env, "observation_space", None), getattr(env, "action_space", None))
        if spaces_of == (self.observation_space, self.action_space):  # else SB3's message below
            check_env_id(self.base_env_id, env, "set_env to")
        try:
            super().set_env(env, force_reset=force_reset)
        except (ValueError, AssertionError) as err:
            raise ValueError(
                f"{err}. This MPCAgent was built for observation space {self.observation_space} "
                f"and action space {self.action_space}: pass an env with exactly these spaces"
            ) from err

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """Save the agent to SB3's zip layout, atomically, with no pickles in it.

        The members are SB3's (``data``, ``policy.pth``, ``pytorch_variables.pth``,
        ``_stable_baselines3_version``, ``system_info.txt``) plus ``world_model.pt``, the world
        model in its own checkpoint format (:meth:`WorldModel.save
        <ccmbrl.models.WorldModel.save>`); ``data`` holds a JSON form of every attribute SB3
        would pickle (spaces, arrays, plugins by their ``config()``, episode statistics) and
        ``policy.pth`` the rest of the policy's state (see
        :class:`~ccmbrl.agents.archive.AgentArchive`). An attribute with no JSON form (an
        unregistered plugin, a learning rate schedule, an unregistered world-model class)
        raises a ``ValueError`` naming it and the fix (e.g. ``exclude=["plugins"]`` here and
        ``plugins=...`` at :meth:`load`). A crash mid-save leaves the previous file intact. The
        replay buffer is saved apart, by :meth:`save_replay_buffer`.

        :param path: destination (``.zip`` added when there is no suffix) or a file object
        :param exclude: attribute names to leave out, in addition to the default ones
        :param include: attribute names to save even though they are excluded by default
        """
        self._archive(exclude, include).write(path)

    def _archive(self, exclude: Any = None, include: Any = None) -> AgentArchive:
        """What :meth:`save` writes: the attributes SB3's ``save`` would keep, the policy's
        state and its world model.

        :param exclude: attribute names to leave out, in addition to the default ones
        :param include: attribute names to save even though they are excluded by default
        :return: the archive
        """
        excluded = set(exclude or []) | set(self._excluded_save_params()) | _NOT_IN_DATA
        excluded -= set(include or [])
        state_dicts, torch_vars = self._get_torch_save_params()
        excluded |= {name.split(".")[0] for name in [*state_dicts, *(torch_vars or [])]}
        return AgentArchive(
            attributes={k: v for k, v in self.__dict__.items() if k not in excluded},
            policy_state=self.get_parameters()["policy"],
            world_model=self.policy.world_model,
            variables={name: recursive_getattr(self, name) for name in torch_vars or []},
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMPCAgent],
        path: Any,
        env: GymEnv | None = None,
        device: torch.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        *,
        allow_pickle: bool = False,
        safe: bool | None = None,
        **kwargs: Any,
    ) -> SelfMPCAgent:
        """Load an agent saved with :meth:`save`; by default nothing in the file is unpickled.

        The agent is rebuilt from the zip's JSON ``data``, its ``.pth`` members read with
        ``torch.load(weights_only=True)`` and its world model read with
        :meth:`WorldModel.load <ccmbrl.models.WorldModel.load>` (weights only, checksum
        verified), through the constructor, so its saved arguments pass the checks a new
        agent's do; zips of the previous layout (format 2: the world model's config in ``data``,
        its weights in ``policy.pth``) load too. Counters (``num_timesteps``, refits), episode
        statistics and weights are restored, so ``learn(..., reset_num_timesteps=False)``
        resumes (load the replay buffer with :meth:`load_replay_buffer`). The zip is checked
        first (CRC of every member, the members an agent needs), and an env of another base env
        than the agent's is refused, even with identical spaces.

        .. warning:: A zip written by SB3's own ``save`` (or by an older ccmbrl for an agent with
           a custom plugin or schedule) holds cloudpickled entries; unpickling a file can run code
           from it, so such a zip is refused with a ``ValueError`` unless you pass
           ``allow_pickle=True`` — only for files you trust — or pass the pickled values by name
           in ``custom_objects``. Zips of this :meth:`save` never need it.

        :param path: path (or seekable file object) of the zip
        :param env: env to run on; must have the saved observation and action spaces and base env
        :param device: torch device
        :param custom_objects: values replacing saved attributes by name (SB3's semantics: the
            saved entry is not decoded, so a pickled one is not unpickled)
        :param print_system_info: print the saving and the current system's info
        :param force_reset: reset the env before the next ``learn``
        :param allow_pickle: unpickle the zip's pickled entries: runs code from the file, so only
            for trusted files (SB3 zips, old ccmbrl zips with custom objects)
        :param safe: deprecated and ignored: loading never unpickles unless ``allow_pickle=True``
            (``safe=False`` no longer unpickles; a ``DeprecationWarning`` says so)
        :param kwargs: attributes or constructor arguments replacing saved ones (e.g.
            ``plugins=[MyPlugin()]``, ``learning_rate=schedule``), checked as a new agent's
        :return: the loaded agent
        """
        if safe is not None:
            warnings.warn(
                f"MPCAgent.load(safe={safe!r}) is deprecated and ignored: loading never "
                "unpickles by default; pass allow_pickle=True only for a trusted SB3 zip "
                "with pickled entries",
                DeprecationWarning,
                stacklevel=2,
            )
        overrides = {**(custom_objects or {}), **kwargs}
        archive = AgentArchive.read(
            path,
            allow_pickle=allow_pickle,
            skip=set(overrides) - {"policy_kwargs"},  # compared with the saved one below
            droppable=_DROPPABLE,
            print_system_info=print_system_info,
        )
        label = archive.label
        unknown = sorted(set(overrides) - _OVERRIDABLE)
        if unknown:
            raise ValueError(
                f"MPCAgent.load got {unknown}, which are not MPCAgent arguments or saved "
                f"attributes: pass only names such as {sorted(CONSTRUCTOR_ATTRIBUTES)[:6]} ..."
            )
        saved_kwargs = archive.attributes.get("policy_kwargs")
        if "policy_kwargs" in kwargs and kwargs["policy_kwargs"] != saved_kwargs:
            raise ValueError(  # as SB3's load: the world model is rebuilt from the zip
                f"policy_kwargs={kwargs['policy_kwargs']!r} differs from the saved "
                f"{saved_kwargs!r}: the world model is rebuilt from the zip, so drop it"
            )
        replaced = sorted({"world_model_class", "world_model_config"} & set(overrides))
        if archive.world_model is not None and replaced:
            raise ValueError(
                f"{label} holds its world model as {WORLD_MODEL_MEMBER} (class, config and "
                f"weights), so {replaced} cannot replace it: drop them from MPCAgent.load"
            )
        saved = {
            **archive.attributes,
            **{CONSTRUCTOR_ATTRIBUTES.get(k, k): v for k, v in overrides.items()},
        }
        try:
            return cls._from_archive(archive, saved, env, device, force_reset)
        except ValueError as err:
            if "spaces do not match" not in str(err):
                raise
            raise ValueError(
                f"cannot load {label} onto this env: {err}. Pass an env with the spaces the "
                "agent was trained on (same pixel env id, size and frames), or env=None to "
                "predict only"
            ) from err

    @classmethod
    def _from_archive(
        cls: type[SelfMPCAgent],
        archive: AgentArchive,
        saved: dict[str, Any],
        env: GymEnv | None,
        device: torch.device | str,
        force_reset: bool,
    ) -> SelfMPCAgent:
        """The agent a zip describes, built through the constructor (its argument checks).

        :param archive: the zip read (its world model and weights)
        :param saved: its attributes, the caller's replacements applied
        :param env: env to run on, or ``None``
        :param device: torch device
        :param force_reset: reset the env before the next ``learn``
        :return: the agent, weights and counters restored
        """
        label = archive.label
        if "observation_space" not in saved or "action_space" not in saved:
            raise ValueError(f"{label} lacks the observation and action spaces: use MPCAgent.save")
        obs_space, act_space = saved["observation_space"], saved["action_space"]
        if not (isinstance(obs_space, gym.Space) and isinstance(act_space, gym.Space)):
            raise ValueError(f"{label}: its observation or action space is not a space")
        check_spaces(obs_space, act_space)
        base_id = saved.get("base_env_id")
        if base_id is not None and not isinstance(base_id, str):
            raise ValueError(
                f"{label}: base_env_id={base_id!r} is not a Gymnasium id (a str such as "
                "'Pendulum-v1'): the file is damaged or was edited"
            )
        if env is not None:
            verbose = saved.get("verbose", 0)
            env = cls._wrap_env(env, verbose if isinstance(verbose, int) else 0)
            check_for_correct_spaces(env, obs_space, act_space)
            check_env_id(base_id, env, f"load {label} onto")
        kwargs = {arg: saved[attr] for arg, attr in CONSTRUCTOR_ATTRIBUTES.items() if attr in saved}
        if isinstance(kwargs.get("policy_kwargs"), dict):
            kwargs["policy_kwargs"] = dict(kwargs["policy_kwargs"])
            kwargs["policy_kwargs"].pop("device", None)  # as SB3's load: the device is the caller's
        world_model: Any = archive.world_model
        if world_model is None:  # format 2 and older: rebuilt from world_model_config
            world_model = saved.get("world_model_class")
            if world_model is not None and not (
                isinstance(world_model, type) and issubclass(world_model, WorldModel)
            ):
                raise ValueError(
                    f"{label}: world_model_class={world_model!r} is not a WorldModel class"
                )
        agent = cls(
            world_model if world_model is not None else "auto",
            env,
            device=device,
            _init_setup_model=False,
            **kwargs,
        )
        policy_class = saved.get("policy_class", "MPCPolicy")
        if isinstance(policy_class, type) and issubclass(policy_class, MPCPolicy):
            agent.policy_class = policy_class  # a custom policy class, unpickled on request
        elif policy_class != "MPCPolicy":
            raise ValueError(f"{label}: policy_class={policy_class!r} is not MPCPolicy")
        if "plugins" in saved:
            if not isinstance(saved["plugins"], (list, tuple)):
                raise ValueError(f"{label}: plugins={saved['plugins']!r} is not a list of plugins")
            agent.plugins = list(saved["plugins"])
        if env is None:
            agent.observation_space, agent.action_space = obs_space, act_space
            if "n_envs" in saved:
                agent.n_envs = _whole(saved["n_envs"], "n_envs", label, low=1)
        agent.base_env_id = base_id
        agent._restore(saved, label, keep_last_obs=env is None or not force_reset)
        agent._setup_model()
        for name, value in archive.variables.items():
            if value is not None:  # SB3's extra tensors (none for MPCAgent so far)
                recursive_setattr(agent, f"{name}.data", value.data)
        try:
            agent.set_parameters(archive.parameters(), exact_match=True, device=device)
        except (RuntimeError, ValueError, KeyError) as e:
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise ValueError(
                f"{label}: the saved weights do not fit the agent it describes ({first}): the "
                "file is damaged or from another version"
            ) from None
        return agent

    def _restore(self, saved: dict[str, Any], label: str, keep_last_obs: bool) -> None:
        """Set a zip's counters, episode statistics and facts, each checked, before setup.

        :param saved: the zip's attributes
        :param label: the zip, for messages
        :param keep_last_obs: also restore the last observations (no env reset is coming)
        """
        for name in _COUNTERS:
            if name in saved:
                setattr(self, name, _whole(saved[name], name, label))
        if "_n_updates" in saved:
            self._n_updates = _whole(saved["_n_updates"], "_n_updates", label)
        last_fit = saved.get("_last_fit_timestep")
        if last_fit is not None:
            last_fit = _whole(last_fit, "_last_fit_timestep", label)
        self._last_fit_timestep = last_fit
        main_size = saved.get("_last_main_fit_size")  # absent from older zips: the next refit
        if main_size is not None:  # fits every stage
            main_size = _whole(main_size, "_last_main_fit_size", label)
        self._last_main_fit_size = main_size
        self._stored_since_main_fit = _whole(
            saved.get("_stored_since_main_fit", 0), "_stored_since_main_fit", label
        )
        progress = saved.get("_current_progress_remaining", 1.0)
        if not (isinstance(progress, numbers.Real) and 0.0 <= float(progress) <= 1.0):
            raise ValueError(f"{label}: _current_progress_remaining={progress!r} is not in [0, 1]")
        self._current_progress_remaining = float(progress)
        if isinstance(saved.get("start_time"), numbers.Real):
            self.start_time = saved["start_time"]
        window = self._stats_window_size
        for name in ("ep_info_buffer", "ep_success_buffer"):
            kept = saved.get(name)  # recreated when absent (zips of format 1)
            if not isinstance(kept, collections.deque):
                kept = collections.deque(maxlen=window)
            setattr(self, name, collections.deque(kept, maxlen=window))
        config = saved.get("world_model_config")
        if config is not None and not isinstance(config, dict):
            raise ValueError(f"{label}: world_model_config={config!r} is not a JSON object")
        self.world_model_config = config
        goal_obs = saved.get("goal_obs")
        if goal_obs is not None and not isinstance(goal_obs, np.ndarray):
            raise ValueError(f"{label}: goal_obs is not an array of the observation space's shape")
        self.goal_obs = goal_obs
        if keep_last_obs:
            for name in (
                "_last_obs",
                "_last_episode_starts",
                "_last_original_obs",
                "_last_prev_actions",
            ):
                value = saved.get(name)
                setattr(self, name, value if isinstance(value, np.ndarray) else None)

    def set_parameters(
        self,
        load_path_or_dict: Any,
        exact_match: bool = True,
        device: torch.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``; a zip path is read as :meth:`load` reads it (weights only,
        the world model from its ``world_model.pt``), never unpickled.

        :param load_path_or_dict: a zip written by :meth:`save` (path or file object), or
            ``{"policy": state dict}`` as :meth:`get_parameters` returns
        :param exact_match: every saved tensor must fit and every weight be set
        :param device: torch device of the loaded tensors
        """
        if not isinstance(load_path_or_dict, dict):
            load_path_or_dict = AgentArchive.read(load_path_or_dict).parameters()
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)

    # -- replay buffer (SB3's off-policy resume contract) --------------------------------------
    def save_replay_buffer(self, path: str | os.PathLike) -> None:
        """Save the replay buffer (SB3's ``save_replay_buffer``) as a dataset folder, no pickle.

        The folder is a :class:`~ccmbrl.data.TransitionDataset` (written atomically, every array
        checksummed), also readable by ``TransitionDataset.load``. ``CheckpointCallback(...,
        save_replay_buffer=True)`` calls this with ``<prefix>_replay_buffer_<n>_steps.pkl``:
        SB3's name, but a folder of raw arrays and a JSON header, not a pickle.

        :param path: the folder to write (an existing dataset there is replaced)
        """
        target = buffer_folder(path, "save_replay_buffer")
        if self.replay_buffer is None:
            raise ValueError("the agent has no replay buffer yet: build it with an env first")
        self.buffer_dataset().save(target)

    def load_replay_buffer(self, path: str | os.PathLike, truncate_last_traj: bool = True) -> None:
        """Replace the replay buffer by one holding the transitions saved at ``path``.

        Counterpart of :meth:`save_replay_buffer` (SB3's ``load_replay_buffer``): nothing is
        unpickled, checksums are verified, and a buffer of another base env or other spaces
        (or more transitions than ``buffer_size``) is refused with a ``ValueError``.

        :param path: a folder written by :meth:`save_replay_buffer`
        :param truncate_last_traj: accepted for SB3's signature; unused (it concerns
            ``HerReplayBuffer`` only)
        """
        source = buffer_folder(path, "load_replay_buffer")
        dataset = TransitionDataset.load(source)
        check_buffer_dataset(
            dataset,
            source,
            self.observation_space,
            self.action_space,
            self.buffer_size,
            self.base_env_id,
        )
        self._attach_replay_buffer(dataset)
