"""MPCAgent: model-based RL (world model refitted on a replay buffer + MPC) as an SB3 algorithm.

The class keeps SB3's protocol (``__init__``, ``_setup_model``, ``learn``, ``train``, ``save`` /
``load``); how its pieces are built from the arguments and the env is in
:mod:`ccmbrl.agents._setup`, its replay buffer in :mod:`ccmbrl.agents.buffer`, its logger's
records in :mod:`ccmbrl.agents._logging` and its zips in :mod:`ccmbrl.agents._io`.
"""

from __future__ import annotations

import numbers
import os
import warnings
from collections.abc import Sequence
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from torchrl.data import TensorDictReplayBuffer

from ccmbrl.agents._io import load_agent, load_buffer, save_agent, save_buffer, set_env_checked
from ccmbrl.agents._logging import (
    ReturnProgressBarCallback,
    dump_logs,
    last_losses,
    warn_if_never_trained,
)
from ccmbrl.agents._setup import (
    check_arguments,
    check_spaces,
    resolve_policy,
    setup_model,
    with_controllability,
)
from ccmbrl.agents.buffer import as_dataset, store_transitions
from ccmbrl.agents.exploration import ColoredActionSampler, check_exploration_beta
from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.data import TransitionDataset
from ccmbrl.models.base import WorldModel
from ccmbrl.recipes import train_model

SelfMPCAgent = TypeVar("SelfMPCAgent", bound="MPCAgent")

#: The first refit waits for this many transitions (one transition has no spread to normalise by).
MIN_FIT_TRANSITIONS = 2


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
        self.n_epochs = None if n_epochs is None else int(n_epochs)
        self.batch_size = None if batch_size is None else int(batch_size)
        self.buffer_size = int(buffer_size)
        self._seed_dataset = dataset
        self._last_fit_timestep: int | None = None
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
        """Build the world model, the policy (planner + cost) and the replay buffer
        (:func:`ccmbrl.agents._setup.setup_model`)."""
        setup_model(self)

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
        """The policy's world model (saved in ``policy.pth``)."""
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
        model's dynamics refit)."""
        dataset = self.buffer_dataset()
        lr = float(self.lr_schedule(self._current_progress_remaining))
        self.policy.set_training_mode(True)
        history = train_model(
            self.policy.world_model,
            dataset,
            plugins=self.plugins,
            epochs=self.n_epochs,
            batch_size=self.batch_size,
            lr=lr,
            refit=self._n_updates > 0,
            seed=None if self.seed is None else self.seed + self._n_updates,
            device=str(self.device),
            progress_bar=self.verbose >= 2,
            logger=self.logger,
        )
        self.policy.set_training_mode(False)
        self._last_fit_losses = last_losses(history)
        self._n_updates += 1
        self._last_fit_timestep = self.num_timesteps
        self.logger.record("train/learning_rate", lr)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("train/buffer_size", len(dataset))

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
                actions, _ = self.predict(
                    self._last_obs, episode_start=self._last_episode_starts, deterministic=False
                )
            new_obs, rewards, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            # the step is stored before the callbacks run, so a CheckpointCallback zip and
            # buffer at num_timesteps=n hold the n transitions taken so far (resumable as is)
            self._update_info_buffer(infos, dones)
            store_transitions(self, actions, new_obs, rewards, dones, infos)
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
        set_env_checked(self, super().set_env, env, force_reset)

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """Save the agent to SB3's zip layout, atomically, with no pickles in it.

        The members are SB3's (``data``, ``policy.pth``, ``pytorch_variables.pth``,
        ``_stable_baselines3_version``, ``system_info.txt``), but ``data`` holds a JSON form of
        every attribute SB3 would pickle (spaces, arrays, the world-model class, plugins,
        episode statistics) and the world model is its JSON ``world_model_config`` plus its
        weights in ``policy.pth``. An attribute with no JSON form (a custom plugin, a learning
        rate schedule, an unregistered world-model class) raises a ``ValueError`` naming it and
        the fix (e.g. ``exclude=["plugins"]`` here and ``plugins=...`` at :meth:`load`). A
        crash mid-save leaves the previous file intact. The replay buffer is saved apart, by
        :meth:`save_replay_buffer`.

        :param path: destination (``.zip`` added when there is no suffix) or a file object
        :param exclude: attribute names to leave out, in addition to the default ones
        :param include: attribute names to save even though they are excluded by default
        """
        save_agent(self, path, exclude, include)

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

        The agent is rebuilt from the zip's JSON ``data`` and its ``.pth`` members read with
        ``torch.load(weights_only=True)``, through the constructor, so its saved arguments pass
        the checks a new agent's do; counters (``num_timesteps``, refits), episode statistics and
        weights are restored, so ``learn(..., reset_num_timesteps=False)`` resumes (load the
        replay buffer with :meth:`load_replay_buffer`). The zip is checked first (CRC of every
        member, the members an agent needs), and an env of another base env than the agent's is
        refused, even with identical spaces.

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
        return load_agent(
            cls,
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            allow_pickle=allow_pickle,
            **kwargs,
        )

    # -- replay buffer (SB3's off-policy resume contract) --------------------------------------
    def save_replay_buffer(self, path: str | os.PathLike) -> None:
        """Save the replay buffer (SB3's ``save_replay_buffer``) as a dataset folder, no pickle.

        The folder is a :class:`~ccmbrl.data.TransitionDataset` (written atomically, every array
        checksummed), also readable by ``TransitionDataset.load``. ``CheckpointCallback(...,
        save_replay_buffer=True)`` calls this with ``<prefix>_replay_buffer_<n>_steps.pkl``:
        SB3's name, but a folder of raw arrays and a JSON header, not a pickle.

        :param path: the folder to write (an existing dataset there is replaced)
        """
        save_buffer(self, path)

    def load_replay_buffer(self, path: str | os.PathLike, truncate_last_traj: bool = True) -> None:
        """Replace the replay buffer by one holding the transitions saved at ``path``.

        Counterpart of :meth:`save_replay_buffer` (SB3's ``load_replay_buffer``): nothing is
        unpickled, checksums are verified, and a buffer of another base env or other spaces
        (or more transitions than ``buffer_size``) is refused with a ``ValueError``.

        :param path: a folder written by :meth:`save_replay_buffer`
        :param truncate_last_traj: accepted for SB3's signature; unused (it concerns
            ``HerReplayBuffer`` only)
        """
        load_buffer(self, path)
