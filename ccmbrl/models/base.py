"""The world-model interface every model in ccmbrl implements."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from ccmbrl._atomic import atomic_open

#: Registered world-model classes by name (``"E2C"``, ``"AE"``, …), used by :meth:`WorldModel.load`
#: and by anything that builds a model from a name (the agent, the CLI, the sweep).
MODELS: dict[str, type[WorldModel]] = {}

_FORMAT = "ccmbrl.world_model/1"
_M = TypeVar("_M", bound="type[WorldModel]")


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


def _checkpoint_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path if path.suffix else path.with_suffix(".pt")


def space_action_dim(space: gym.Space) -> int:
    """Size of an action inside a model: the Box's flat size, or the number of Discrete choices.

    :param space: the env's action space
    :return: the model-side action size ``m``
    """
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape))
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )


def to_model_action(
    space: gym.Space, action: Any, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """Env actions -> model actions: a Box scaled to [-1, 1], a Discrete one-hot.

    :param space: the env's action space
    :param action: env actions, shape ``(..., *space.shape)`` for a Box or ``(...)`` for Discrete
    :param device: device of the returned tensor
    :return: float32 tensor of shape ``(..., m)``
    """
    if isinstance(space, gym.spaces.Discrete):
        a = torch.as_tensor(np.asarray(action) if not torch.is_tensor(action) else action)
        a = a.to(device=device, dtype=torch.long) - int(space.start)
        return nn.functional.one_hot(a, int(space.n)).to(torch.float32)
    if isinstance(space, gym.spaces.Box):
        a = torch.as_tensor(action, dtype=torch.float32, device=device)
        low = torch.as_tensor(space.low, dtype=torch.float32, device=device).reshape(-1)
        high = torch.as_tensor(space.high, dtype=torch.float32, device=device).reshape(-1)
        a = a.reshape(*a.shape[: a.dim() - len(space.shape)], -1)
        return (2.0 * (a - low) / (high - low) - 1.0).clamp(-1.0, 1.0)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )


def from_model_action(space: gym.Space, action: torch.Tensor) -> np.ndarray:
    """Model actions -> env actions: [-1, 1] rescaled to the Box, or the argmax for Discrete.

    :param space: the env's action space
    :param action: model actions of shape ``(..., m)``
    :return: env actions as a numpy array
    """
    a = action.detach().cpu()
    if isinstance(space, gym.spaces.Discrete):
        return (a.argmax(-1) + int(space.start)).numpy().astype(np.int64)
    if isinstance(space, gym.spaces.Box):
        low = torch.as_tensor(space.low, dtype=torch.float32).reshape(-1)
        high = torch.as_tensor(space.high, dtype=torch.float32).reshape(-1)
        env_a = low + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (high - low)
        return env_a.reshape(*a.shape[:-1], *space.shape).numpy().astype(space.dtype)
    raise TypeError(
        f"action space {space!r} is not supported: "
        "use a gymnasium.spaces.Box or Discrete action space"
    )


class WorldModel(nn.Module):
    """Base class of latent dynamics models: ``z' = transition(z, a)`` learned from pixels.

    Subclasses implement :meth:`encode`, :meth:`decode`, :meth:`transition` and :meth:`loss`;
    :meth:`linearize` defaults to batched autograd Jacobians of :meth:`transition`.
    Actions inside a model are already in model space (Box scaled to [-1, 1], Discrete one-hot);
    see :func:`to_model_action`.

    :param obs_shape: observation shape ``(frames, H, W)``
    :param action_dim: model-side action size ``m``
    :param latent_dim: latent size ``n``
    """

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, latent_dim: int) -> None:
        super().__init__()
        obs_shape = tuple(int(s) for s in obs_shape)
        if len(obs_shape) != 3 or min(obs_shape) <= 0:
            raise ValueError(
                f"obs_shape={obs_shape} is not a (frames, H, W) shape of positive sizes: "
                "pass the pixel env's observation_space.shape"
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

        :param z: latents
        :return: probabilities
        """
        raise NotImplementedError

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

        :param obs: uint8 (scaled by 1/255) or float observations ``(..., F, H, W)``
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

    # -- construction from an env ---------------------------------------------------------------
    @classmethod
    def for_spaces(cls, observation_space: gym.Space, action_space: gym.Space, **kwargs: Any):
        """Build the model for a pixel observation space and an action space.

        :param observation_space: a ``Box`` of shape ``(frames, H, W)``
        :param action_space: a ``Box`` or ``Discrete`` action space
        :param kwargs: further constructor arguments (e.g. ``latent_dim``)
        :return: the model
        """
        shape = getattr(observation_space, "shape", None)
        if not isinstance(observation_space, gym.spaces.Box) or shape is None or len(shape) != 3:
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
        :param kwargs: further constructor arguments
        :return: the model
        """
        if isinstance(env, str):
            import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)

            made = gym.make(env)
            try:
                return cls.for_spaces(made.observation_space, made.action_space, **kwargs)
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
        return cls.for_spaces(obs_space, act_space, **kwargs)

    # -- persistence ---------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to one file (``.pt`` added when ``path`` has no suffix), atomically.

        The file holds the registered class name, :meth:`config` as a JSON string and the state
        dict, so :meth:`load` needs no unpickling of arbitrary objects.

        :param path: destination file
        :return: the path written
        """
        name = next((k for k, v in MODELS.items() if v is type(self)), None)
        if name is None:
            raise TypeError(
                f"{type(self).__name__} is not registered: decorate it with "
                "ccmbrl.models.register_model so it can be loaded again"
            )
        path = _checkpoint_path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "format": _FORMAT,
            "class": name,
            "config": json.dumps(self.config()),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        with atomic_open(path, "wb") as f:
            torch.save(payload, f)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, device: torch.device | str = "cpu") -> WorldModel:
        """Rebuild a saved model (any registered class) from :meth:`save`'s file.

        :param path: the file (``.pt`` is tried when ``path`` has no suffix and does not exist)
        :param device: device to put the model on
        :return: the model, in eval mode
        """
        path = Path(path)
        if not path.exists():
            path = _checkpoint_path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"no saved world model at {str(path)!r}: pass a path from save()"
            )
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
            raise ValueError(f"{str(path)!r} is not a ccmbrl world-model file written by save()")
        model_cls = model_class(payload["class"])
        if cls is not WorldModel and not issubclass(model_cls, cls):
            raise TypeError(
                f"{str(path)!r} holds a {payload['class']} model, not a {cls.__name__}: "
                "load it with WorldModel.load"
            )
        model = model_cls(**json.loads(payload["config"]))
        model.load_state_dict(payload["state_dict"])
        return model.to(device).eval()
