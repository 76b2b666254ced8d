"""The world-model interface every model in ccmbrl implements.

Also the model registry (:data:`MODELS`) and the training-recipe :class:`Stage` a model declares
(:meth:`WorldModel.recipe_stages`, run by :func:`ccmbrl.recipes.train_model`); the action
conversions live in
:mod:`ccmbrl.models.actions` and the file format of ``save`` / ``load`` in
:mod:`ccmbrl.models.checkpoint`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, ClassVar, TypeAlias, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

# re-exported: planners, evaluators and tests import the action conversions from here
from ccmbrl.envs import base_env_id
from ccmbrl.models.actions import from_model_action, space_action_dim, to_model_action  # noqa: F401
from ccmbrl.models.checkpoint import read_checkpoint, write_checkpoint

#: Registered world-model classes by name (``"E2C"``, ``"AE"``, …), used by :meth:`WorldModel.load`
#: and by anything that builds a model from a name (the agent, the CLI, the sweep).
MODELS: dict[str, type[WorldModel]] = {}

_M = TypeVar("_M", bound="type[WorldModel]")

#: What a recurrent model filters over time (:meth:`WorldModel.update`): a tensor whose first
#: dimension is the batch of envs, or a tuple / dict of such tensors.
Belief: TypeAlias = "torch.Tensor | tuple[Belief, ...] | Mapping[str, Belief]"

#: The training settings of a model whose ``train_defaults`` leave them out.
TRAIN_DEFAULTS: dict[str, Any] = {"epochs": 20, "batch_size": 256, "lr": 3e-4}


@dataclass(frozen=True)
class Stage:
    """One step of a model's training recipe; :func:`ccmbrl.recipes.train_model` runs a model's
    :meth:`WorldModel.recipe_stages` in order.

    A stage is run as ``fit(model, dataset, epochs=, batch_size=, lr=, plugins=, seed=,
    progress_bar=, **fit_kwargs)`` (:func:`ccmbrl.training.fit`), or, with ``method``, by the
    recipe's runner of that name (:data:`ccmbrl.recipes.STAGE_RUNNERS`: ``"fit_dynamics"`` is
    :func:`ccmbrl.recipes.fit_dynamics`, the latent dynamics on the frozen encoder's codes) with
    the same arguments, or else by the model's own method of that name (the same arguments, less
    ``model``); each returns its history like ``fit``.

    :param name: the stage's name (``"model"``, ``"dynamics"``, …); the history of every stage but
        the first is returned with its keys prefixed ``"<name>/"``
    :param epochs: passes over the data
    :param batch_size: mini-batch size
    :param lr: learning rate
    :param plugins: whether the caller's loss plugins (e.g. ``ControllabilityLoss``) apply in this
        stage: in a decoupled recipe, the stage that learns the latent dynamics
    :param fit_kwargs: whether the caller's further ``fit`` arguments (``logger``,
        ``tensorboard_log``, ``checkpoint``, ``resume``, ``callback``, ``device``, …) go to this
        stage
    :param method: what runs this stage: a runner of :data:`ccmbrl.recipes.STAGE_RUNNERS`
        (``"fit_dynamics"``) or a method of the model; ``None``: ``fit`` on the model itself
    :param reinit: start the stage from freshly initialised weights of what it fits: its runner
        (or method) is called with ``reinit=True`` (``fit_dynamics``: a new inner dynamics model,
        ``model.new_dynamics()``). Needs a ``method``: ``fit`` on the whole model has no part to
        re-initialise
    """

    name: str
    epochs: int
    batch_size: int
    lr: float
    plugins: bool = True
    fit_kwargs: bool = True
    method: str | None = None
    reinit: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name or "/" in self.name:
            raise ValueError(
                f"Stage name={self.name!r} must be a non-empty string without '/', "
                "e.g. 'model' or 'dynamics' (it prefixes the stage's history keys)"
            )
        if self.method is not None and (
            not isinstance(self.method, str) or not self.method.isidentifier()
        ):
            raise ValueError(
                f"Stage method={self.method!r} must name a stage runner of "
                "ccmbrl.recipes.STAGE_RUNNERS (e.g. 'fit_dynamics') or a method of the model, "
                "or be None (train the model itself with fit)"
            )
        if self.reinit and self.method is None:
            raise ValueError(
                f"Stage {self.name!r} has reinit=True but method=None: fit on the whole model has "
                "no part to re-initialise; name the runner that re-initialises what it fits "
                "(e.g. method='fit_dynamics') or leave reinit=False"
            )


def register_model(cls: _M, name: str | None = None) -> _M:
    """Register a :class:`WorldModel` subclass in :data:`MODELS` (usable as a class decorator).

    :param cls: the model class; it must be rebuildable as ``cls(**model.config())``
    :param name: registry name (default: the class name)
    :return: the class, unchanged
    """
    if not (isinstance(cls, type) and issubclass(cls, WorldModel)):
        raise TypeError(
            f"{cls!r} is not a WorldModel subclass: only world models can be registered"
        )
    key = name or cls.__name__
    if key in MODELS and MODELS[key] is not cls:
        raise ValueError(f"a different model is already registered as {key!r}: pick another name")
    MODELS[key] = cls
    return cls


def model_class(name: str) -> type[WorldModel]:
    """The registered class called ``name``, with a clear error listing the known names.

    :param name: a key of :data:`MODELS`
    :return: the class
    """
    if name not in MODELS:
        raise ValueError(f"unknown world model {name!r}: choose one of {sorted(MODELS)}")
    return MODELS[name]


class WorldModel(nn.Module):
    """Base class of latent dynamics models: ``z' = transition(z, a)`` learned from pixels.

    Subclasses implement :meth:`encode`, :meth:`transition` and :meth:`loss`; :meth:`decode` is
    optional (a decoder-free model, e.g. a contrastive or latent-consistency one, leaves it out,
    and :attr:`has_decoder` is then ``False``: image logs and pixel predictions are skipped);
    :meth:`linearize` defaults to batched autograd Jacobians of :meth:`transition`. The training
    recipe is :attr:`train_defaults`, turned into ordered stages by :meth:`recipe_stages`.
    Actions inside a model are already in model space (Box scaled to [-1, 1], Discrete one-hot);
    see :func:`to_model_action`.

    Models that plan on the env's own objective also implement :meth:`reward` (and set
    :attr:`has_reward`), and, for envs that terminate, :meth:`continuation`.

    A recurrent model (an RSSM: PlaNet, Dreamer) sets :attr:`is_recurrent` and implements the
    filter :meth:`init_belief`, :meth:`update` and :meth:`belief_latent`: the MPC controller then
    keeps one belief per env, resets it at episode starts, updates it with each observation and
    the action it returned before, and plans from :meth:`belief_latent`. A model that sets
    :attr:`sequence_length` trains on windows of consecutive transitions (``fit`` passes batches
    ``(B, L, ...)`` drawn from :meth:`ccmbrl.data.TransitionDataset.sequences`).

    :param obs_shape: observation shape: ``(frames, H, W)`` for pixels, ``(d,)`` for states
    :param action_dim: model-side action size ``m``
    :param latent_dim: latent size ``n``
    """

    #: Whether :meth:`reward` is implemented (planning on the predicted return is possible).
    has_reward: bool = False
    #: Dimensions of the observations :meth:`for_spaces` accepts: 3 for images, 1 for states.
    obs_ndim: int = 3
    #: The training recipe's settings over :data:`TRAIN_DEFAULTS` (see :meth:`recipe_stages`):
    #: ``epochs``, ``batch_size``, ``lr``, optionally ``refit_epochs``; a model with a recipe of
    #: its own (FrameAE) keeps its further stages' settings here too.
    train_defaults: ClassVar[Mapping[str, Any]] = MappingProxyType({})
    #: Whether the model filters a belief over time (:meth:`init_belief`, :meth:`update`,
    #: :meth:`belief_latent`), so a controller must carry it from step to step. ``False``: each
    #: observation is encoded afresh (:meth:`encode`), as for every stateless model.
    is_recurrent: bool = False
    #: ``None``: ``fit`` trains on batches of single transitions. An integer ``L``: on batches
    #: of windows of ``L`` consecutive transitions, every field shaped ``(B, L, ...)``
    #: (:meth:`ccmbrl.data.TransitionDataset.sequences`), which only data collected along
    #: trajectories has (``collect(..., sampler="rollout")``, an agent's replay buffer).
    sequence_length: int | None = None

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, latent_dim: int) -> None:
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        if not obs_shape or min(obs_shape) <= 0:
            raise ValueError(
                f"obs_shape={obs_shape} is not a shape of positive sizes: pass the env's "
                "observation_space.shape ((frames, H, W) for a pixel env, (d,) for a state env)"
            )
        if int(action_dim) <= 0 or int(latent_dim) <= 0:
            raise ValueError(
                f"action_dim={action_dim} and latent_dim={latent_dim} "
                "must both be positive integers"
            )
        self.obs_shape = obs_shape
        self.action_dim = int(action_dim)
        self.latent_dim = int(latent_dim)

    # -- the interface -------------------------------------------------------------------------
    def encode(self, obs: torch.Tensor) -> torch.distributions.Normal:
        """Posterior over latents for observations ``(..., F, H, W)`` (uint8 or float in [0, 1]).

        :param obs: observations; uint8 is scaled to [0, 1] inside
        :return: a diagonal Normal with batch shape ``(..., n)``
        """
        raise NotImplementedError

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Pixel probabilities in [0, 1] of shape ``(..., F, H, W)`` for latents ``(..., n)``.

        Optional: a model without a decoder leaves it out (:attr:`has_decoder` is ``False``).

        :param z: latents
        :return: probabilities
        :raises NotImplementedError: the model has no decoder
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no decoder (has_decoder is False): it cannot turn latents "
            "into images; check model.has_decoder before decoding, or use a model with decode(z) "
            "(e.g. FrameAE or E2C) for image logs and pixel predictions"
        )

    @property
    def has_decoder(self) -> bool:
        """Whether :meth:`decode` is implemented (the class overrides it). A model that overrides
        ``decode`` only to raise sets ``has_decoder = False`` on its class."""
        return type(self).decode is not WorldModel.decode

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Mean of the next latent for latents ``(..., n)`` and model actions ``(..., m)``.

        :param z: latents
        :param a: model-space actions
        :return: next latents ``(..., n)``
        """
        raise NotImplementedError

    def loss(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """The model's own training objective on a batch with ``obs``, ``action``, ``next_obs``.

        ``batch["action"]`` is in model space. Implementations store the encoder mean of
        ``obs`` in ``info["_z"]`` (a tensor, kept in the graph) so loss plugins reuse it.

        :param batch: mapping or TensorDict
        :return: ``(loss, info)``; info maps names to floats for logging
        """
        raise NotImplementedError

    # -- optional heads ------------------------------------------------------------------------
    def reward(self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor) -> torch.Tensor:
        """Predicted env reward of the step ``z --a--> z_next``, shape ``(...)``.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :param z_next: next latents ``(..., n)``
        :return: rewards
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no reward head: plan with a QuadraticCost instead"
        )

    def continuation(
        self, z: torch.Tensor, a: torch.Tensor, z_next: torch.Tensor
    ) -> torch.Tensor | None:
        """Predicted probability that the step ``z --a--> z_next`` does not terminate, ``(...)``.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :param z_next: next latents ``(..., n)``
        :return: probabilities, or ``None`` for a model that never predicts termination
        """
        return None

    # -- the belief filter (recurrent models; stateless defaults) -------------------------------
    def init_belief(self, batch: int) -> Belief:
        """The belief of ``batch`` envs before any observation (an episode start).

        Default: zero latents ``(batch, n)`` on the model's device (a stateless model never
        reads them).

        :param batch: number of envs
        :return: the belief, first dimension ``batch``
        """
        if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 0:
            raise ValueError(f"batch={batch!r} must be a whole number of envs >= 0, e.g. 1")
        return torch.zeros(batch, self.latent_dim, device=self.device)

    def update(self, belief: Belief, obs: torch.Tensor, action: torch.Tensor) -> Belief:
        """The posterior belief after seeing ``obs`` having taken ``action`` from ``belief``.

        ``action`` is the model-space action ``(B, m)`` taken before ``obs`` was observed:
        zeros at the first step after :meth:`init_belief`. Default (stateless): the encoder
        mean of ``obs``; the belief and the action are ignored.

        :param belief: the belief before the step (:meth:`init_belief` or an earlier update)
        :param obs: observations ``(B, *obs_shape)``, uint8 or float in [0, 1]
        :param action: model-space actions ``(B, m)``
        :return: the new belief
        """
        return self.encode(obs).mean

    def belief_latent(self, belief: Belief) -> torch.Tensor:
        """The latent ``(B, n)`` the planner starts from, given a belief.

        Default: the belief itself (a deterministic-state model whose belief is its latent).

        :param belief: a belief from :meth:`update`
        :return: latents ``(B, n)``
        """
        if not torch.is_tensor(belief):
            raise TypeError(
                f"{type(self).__name__}'s belief is a {type(belief).__name__}, not a latent "
                "tensor: override belief_latent(belief) to return the (B, n) latent to plan from"
            )
        return belief

    def prepare(self, data: Mapping[str, torch.Tensor]) -> None:
        """Called by :func:`ccmbrl.training.fit` once before training with the whole dataset
        (``obs``, ``action``, ``next_obs``, ``reward``, ``terminated`` tensors), e.g. to set
        input normalisation. The default does nothing.

        :param data: the dataset's tensors
        """
        return None

    # -- training recipe -----------------------------------------------------------------------
    def recipe_stages(self, *, refit: bool = False) -> list[Stage]:
        """The model's training recipe: the stages :func:`ccmbrl.recipes.train_model` runs in
        order, with the settings of :attr:`train_defaults` (over :data:`TRAIN_DEFAULTS`).

        The default is one stage, ``"model"`` (``fit`` on the model, with the plugins). A model
        with another recipe overrides this (FrameAE: the autoencoder, then its latent dynamics
        on the frozen codes).

        :param refit: the stages of a refit of an already trained model (the agent's refits):
            ``refit_epochs`` replaces the epochs where declared
        :return: the stages, in order
        """
        r = {**TRAIN_DEFAULTS, **dict(self.train_defaults or {})}
        epochs = r.get("refit_epochs", r["epochs"]) if refit else r["epochs"]
        return [Stage("model", epochs, r["batch_size"], r["lr"])]

    # -- defaults ------------------------------------------------------------------------------
    def linearize(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Local linearisation ``A = ∂f/∂z`` (..., n, n) and ``B = ∂f/∂a`` (..., n, m).

        Default: autograd Jacobians of :meth:`transition` through ``torch.func`` (jacrev + vmap),
        differentiable so a loss can back-propagate through them.

        :param z: latents ``(..., n)``
        :param a: model-space actions ``(..., m)``
        :return: ``(A, B)``
        """
        batch_shape = torch.broadcast_shapes(z.shape[:-1], a.shape[:-1])
        zf = z.expand(*batch_shape, z.shape[-1]).reshape(-1, z.shape[-1])
        af = a.expand(*batch_shape, a.shape[-1]).reshape(-1, a.shape[-1])

        def f(zi: torch.Tensor, ai: torch.Tensor) -> torch.Tensor:
            return self.transition(zi.unsqueeze(0), ai.unsqueeze(0)).squeeze(0)

        A, B = torch.func.vmap(torch.func.jacrev(f, argnums=(0, 1)))(zf, af)
        n, m = z.shape[-1], a.shape[-1]
        return A.reshape(*batch_shape, n, n), B.reshape(*batch_shape, n, m)

    def preprocess(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations as float32 in [0, 1] on the model's device, with a clear error on bad input.

        :param obs: uint8 (scaled by 1/255) or float observations ``(..., F, H, W)``; float
            images must already lie in [0, 1]
        :return: float32 tensor
        """
        obs = torch.as_tensor(obs)
        if tuple(obs.shape[-3:]) != self.obs_shape:
            raise ValueError(
                f"observation shape {tuple(obs.shape)} does not end in the model's obs_shape "
                f"{self.obs_shape}: pass observations of the env the model was built for"
            )
        device = self.device
        if obs.dtype == torch.uint8:
            return obs.to(device=device, dtype=torch.float32).div_(255.0)
        if not torch.is_floating_point(obs):
            raise TypeError(f"observation dtype {obs.dtype} is not supported: pass uint8 or float")
        obs = obs.to(device=device, dtype=torch.float32)
        if not torch.isfinite(obs).all():
            raise ValueError(
                "observations contain NaN or inf: check the data or the env's renderer"
            )
        if len(self.obs_shape) == 3 and obs.numel():  # images: floats are intensities in [0, 1]
            lo, hi = obs.min().item(), obs.max().item()
            if lo < 0.0 or hi > 1.0:
                raise ValueError(
                    f"float image observations must lie in [0, 1], got values in [{lo:.4g}, "
                    f"{hi:.4g}]: pass the env's uint8 images, or divide 0..255 floats by 255"
                )
        return obs

    @property
    def device(self) -> torch.device:
        """Device of the model's parameters (CPU for a model without parameters)."""
        p = next(self.parameters(), None)
        return p.device if p is not None else torch.device("cpu")

    def config(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments, so :meth:`load` can rebuild the model."""
        return {
            "obs_shape": list(self.obs_shape),
            "action_dim": self.action_dim,
            "latent_dim": self.latent_dim,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> WorldModel:
        """Rebuild the model from :meth:`config` as saved (:meth:`load`, an agent zip). A class
        whose defaults moved overrides it to give a file written before the move its old meaning.

        :param config: the saved constructor arguments
        :return: the model (untrained weights)
        """
        return cls(**config)

    # -- construction from an env ---------------------------------------------------------------

    @classmethod
    def merge_task_defaults(
        cls, defaults: dict[str, Any], kwargs: dict[str, Any]
    ) -> dict[str, Any]:
        """The constructor arguments of :meth:`for_env`: the task's defaults, then the caller's.

        :param defaults: :meth:`task_defaults` of the env's task
        :param kwargs: the caller's arguments (they win)
        :return: the merged arguments
        """
        return {**defaults, **kwargs}

    @classmethod
    def task_defaults(cls, task: Any) -> dict[str, Any]:
        """Constructor arguments this model takes from a task's facts (:class:`ccmbrl.tasks.Task`),
        e.g. a termination head for envs that terminate. The default takes none.

        :param task: the env's task, or ``None`` when the env has no registered task
        :return: keyword arguments (the user's own arguments override them)
        """
        return {}

    @classmethod
    def for_spaces(cls, observation_space: gym.Space, action_space: gym.Space, **kwargs: Any):
        """Build the model for an observation space of its kind and an action space.

        The observation space must be a ``Box`` with :attr:`obs_ndim` dimensions: ``(frames,
        H, W)`` images for pixel models, ``(d,)`` for state models.

        :param observation_space: the env's observation space
        :param action_space: a ``Box`` or ``Discrete`` action space
        :param kwargs: further constructor arguments (e.g. ``latent_dim``)
        :return: the model
        """
        shape = getattr(observation_space, "shape", None)
        box = isinstance(observation_space, gym.spaces.Box) and shape is not None
        if not box or len(shape) != cls.obs_ndim:
            if cls.obs_ndim == 1:
                raise ValueError(
                    f"observation space {observation_space!r} is not a flat state Box (d,): "
                    f"{cls.__name__} needs state observations (e.g. 'Pendulum-v1'); for pixels "
                    "use a pixel model"
                )
            raise ValueError(
                f"observation space {observation_space!r} is not a (frames, H, W) image Box: "
                "wrap the env in ccmbrl.envs.PixelObservation or use a ccmbrl/Pixel* env id"
            )
        return cls(tuple(shape), space_action_dim(action_space), **kwargs)

    @classmethod
    def for_env(cls, env: str | gym.Env, **kwargs: Any):
        """Build the model for an env id (e.g. ``"ccmbrl/PixelPendulum-v1"``) or an env instance.

        The architecture preset follows from the observation size (see the model's docs).

        :param env: a registered Gymnasium id or an env (or vector env) with pixel observations
        :param kwargs: further constructor arguments (over the env task's
            :meth:`task_defaults`)
        :return: the model
        """
        if isinstance(env, str):
            import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)

            made = gym.make(env)
            try:
                return cls.for_env(made, **kwargs)
            finally:
                made.close()
        obs_space = getattr(env, "single_observation_space", None) or getattr(
            env, "observation_space", None
        )
        act_space = getattr(env, "single_action_space", None) or getattr(env, "action_space", None)
        if obs_space is None or act_space is None:
            raise TypeError(
                f"env={env!r} is neither an env id nor an env with observation/action spaces"
            )
        if isinstance(env, gym.Env):  # the task's facts first, the caller's arguments win
            from ccmbrl.tasks import TASKS

            base = base_env_id(env, default=None)
            task = TASKS.get(base or "")
            defaults = cls.task_defaults(task)
            kwargs = cls.merge_task_defaults(defaults, kwargs)
            model = cls.for_spaces(obs_space, act_space, **kwargs)
            # what the model is for, so fit refuses data of another env or time step
            from ccmbrl.data import space_to_json

            model.trained_on = {
                "env_id": env.spec.id if env.spec is not None else None,
                "base_env_id": base,
                "action_space": space_to_json(act_space),
                "dt": None if task is None else task.env_dt(env),
            }
            return model
        return cls.for_spaces(obs_space, act_space, **kwargs)

    # -- persistence ---------------------------------------------------------------------------
    def save(
        self, path: str | os.PathLike, *, training_state: Mapping[str, Any] | None = None
    ) -> Path:
        """Write the model to one file (``.pt`` added when ``path`` has no suffix), atomically.

        The file holds the registered class name, :meth:`config` and :attr:`trained_on` as JSON
        strings, the state dict and a BLAKE2b checksum of all of it, so :meth:`load` needs no
        unpickling of arbitrary objects and detects a damaged file. The file is written to a
        temporary name and renamed: a crash mid-save leaves the previous file intact.

        :param path: destination file
        :param training_state: tensors and plain values to resume training from (written by
            :func:`ccmbrl.training.fit`'s ``checkpoint``; ignored by :meth:`load`)
        :return: the path written
        """
        name = next((k for k, v in MODELS.items() if v is type(self)), None)
        if name is None:
            raise TypeError(
                f"{type(self).__name__} is not registered: decorate it with "
                "ccmbrl.models.register_model so it can be loaded again"
            )
        return write_checkpoint(path, self, name, training_state)

    @classmethod
    def load(cls, path: str | os.PathLike, device: torch.device | str = "cpu") -> WorldModel:
        """Rebuild a saved model (any registered class) from :meth:`save`'s file.

        Loading is safe for untrusted files: the file is read with ``torch.load(...,
        weights_only=True)`` (tensors and plain values only), and its checksum is verified.
        Anything else — an agent zip, a foreign or damaged file — raises a ``ValueError`` naming
        the file and the problem.

        :param path: the file (``.pt`` is tried when ``path`` has no suffix and does not exist)
        :param device: device to put the model on
        :return: the model, in eval mode
        """
        path, payload = read_checkpoint(path)
        model_cls = model_class(payload["class"])
        if cls is not WorldModel and not issubclass(model_cls, cls):
            raise TypeError(
                f"{str(path)!r} holds a {payload['class']} model, not a {cls.__name__}: "
                "load it with WorldModel.load"
            )
        try:
            config = json.loads(payload["config"])
            trained_on = json.loads(payload.get("trained_on", "null"))
        except (TypeError, ValueError) as e:
            raise ValueError(f"{str(path)!r} has a damaged config ({e}): save it again") from None
        if not isinstance(config, dict):
            raise ValueError(f"{str(path)!r} has config={config!r}, not a dict: save it again")
        try:
            model = model_cls.from_config(config)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"{str(path)!r} holds a {payload['class']} config this ccmbrl cannot build ({e}): "
                "save it again with this version"
            ) from None
        try:
            model.load_state_dict(payload["state_dict"])
        except (RuntimeError, TypeError, AttributeError) as e:
            first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
            raise ValueError(
                f"{str(path)!r} has weights that do not fit a {payload['class']}{config} "
                f"({first}): the file is damaged or from another version; save it again"
            ) from None
        if trained_on is not None:
            model.trained_on = trained_on
        return model.to(device).eval()
