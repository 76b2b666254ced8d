"""What :func:`ccmbrl.training.fit` checks at its seams: a dataset's tensors (data → training),
a model's loss (model → training), and that new data is of the env a model was trained on."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from ccmbrl.models.actions import space_action_dim, to_model_action
from ccmbrl.models.base import WorldModel


def _field(dataset: Any, name: str) -> Any:
    value = getattr(dataset, name, None)
    if value is None and isinstance(dataset, Mapping):
        value = dataset.get(name)
    if value is None:
        raise TypeError(
            f"dataset {type(dataset).__name__} has no {name!r}: "
            "pass a ccmbrl.data.TransitionDataset"
        )
    return value


def dataset_tensors(model: WorldModel, dataset: Any) -> dict[str, torch.Tensor]:
    """Check ``dataset`` against ``model``; return ``obs``, ``next_obs``, model-space ``action``.

    Observations stay in their stored dtype (uint8: converted per batch inside the model).

    :param model: the world model
    :param dataset: a :class:`~ccmbrl.data.TransitionDataset`
    :return: tensors of first dimension N, on the CPU
    """
    obs = torch.as_tensor(_field(dataset, "obs"))
    next_obs = torch.as_tensor(_field(dataset, "next_obs"))
    action_space = _field(dataset, "action_space")
    if len(obs) == 0:
        raise ValueError("the dataset is empty: collect some transitions first")
    for name, x in (("obs", obs), ("next_obs", next_obs)):
        if tuple(x.shape[1:]) != model.obs_shape:
            raise ValueError(
                f"dataset {name} has shape {tuple(x.shape[1:])} per sample but the model expects "
                f"{model.obs_shape}: build the model for the dataset's env (E2C.for_env)"
            )
        if len(x) != len(obs):
            raise ValueError(
                f"dataset {name} has {len(x)} rows, obs has {len(obs)}: they must match"
            )
        if torch.is_floating_point(x) and not torch.isfinite(x).all():
            raise ValueError(f"dataset {name} contains NaN or inf: check the data or the renderer")
    m = space_action_dim(action_space)
    if m != model.action_dim:
        raise ValueError(
            f"dataset action space {action_space} has model-side size {m} but the model has "
            f"action_dim={model.action_dim}: build the model for the dataset's env"
        )
    action = to_model_action(action_space, torch.as_tensor(_field(dataset, "action")))
    if len(action) != len(obs) or not torch.isfinite(action).all():
        raise ValueError("dataset actions must be finite, one per observation")
    out = {"obs": obs, "next_obs": next_obs, "action": action}
    for name in ("reward", "terminated"):  # for models with reward / termination heads
        value = getattr(dataset, name, None)
        if value is not None:
            out[name] = torch.as_tensor(value).reshape(len(obs))
    return out


def model_loss(
    model: WorldModel, batch: Mapping[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    """``model.loss(batch)`` split into the loss, the floats to log and the latents plugins reuse.

    :param model: the world model
    :param batch: a training batch
    :return: ``(loss, info, z)``; ``z`` is what the model returned as ``info["_z"]``
    """
    out = model.loss(batch)
    if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[1], Mapping)):
        raise TypeError(
            f"{type(model).__name__}.loss(batch) returned {type(out).__name__}: return "
            '(loss, info) with info["_z"] the encoder mean of batch["obs"] (a tensor in the graph)'
        )
    loss, info = out
    info = dict(info)
    z = info.pop("_z", None)
    if not torch.is_tensor(z):
        raise TypeError(
            f"{type(model).__name__}.loss(batch) returned info without the latents: put the "
            'encoder mean of batch["obs"] (a tensor, kept in the graph) in info["_z"], so that '
            "loss plugins such as ControllabilityLoss can reuse it"
        )
    return loss, info, z


def _base_id(env_id: str | None) -> str | None:
    """The base env under a registered pixel env id (``ccmbrl/PixelPendulum-v1`` → Pendulum)."""
    if env_id is None:
        return None
    import gymnasium as gym

    try:
        return gym.spec(env_id).kwargs.get("base_env_id") or env_id
    except gym.error.Error:
        return env_id


def data_spec(dataset: Any) -> dict[str, Any] | None:
    """What a model trained on ``dataset`` is for: base env id and action space (JSON)."""
    from ccmbrl.data import space_to_json

    space = getattr(dataset, "action_space", None)
    env_id = getattr(dataset, "env_id", None)
    meta = getattr(dataset, "meta", None) or {}
    base = meta.get("base_env_id") if isinstance(meta, Mapping) else None
    base = base or _base_id(env_id)
    if space is None and base is None:
        return None
    try:
        space_json = None if space is None else space_to_json(space)
    except TypeError:
        space_json = None
    dt = meta.get("dt") if isinstance(meta, Mapping) else None
    return {"env_id": env_id, "base_env_id": base, "action_space": space_json, "dt": dt}


def check_compatible(model: WorldModel, spec: dict[str, Any] | None) -> None:
    """Refuse data of another env than the data ``model`` was trained on (``model.trained_on``)."""
    prev = getattr(model, "trained_on", None)
    if not isinstance(prev, Mapping) or spec is None:
        return
    for key, what in (
        ("base_env_id", "env"),
        ("action_space", "action space"),
        ("dt", "time step"),
    ):
        old, new = prev.get(key), spec.get(key)
        if old is not None and new is not None and old != new:
            raise ValueError(
                f"the model was trained on data of {what} {old!r} but this dataset's {what} is "
                f"{new!r}: build a model for this env (e.g. E2C.for_env(...)), or set "
                "model.trained_on = None to fine-tune across envs on purpose"
            )
