"""What :func:`ccmbrl.training.fit` checks at its seams: a dataset's tensors (data → training),
a model's loss (model → training), and that new data is of the env a model was trained on."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import torch

from ccmbrl.envs import base_env_id
from ccmbrl.models.actions import space_action_dim, to_model_action
from ccmbrl.models.base import WorldModel

#: Rows of each array hashed into a dataset's fingerprint (evenly spaced, first and last included).
_FINGERPRINT_ROWS = 64


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN/inf loss or gradient; the model keeps its last good parameters."""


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
    prev = getattr(dataset, "prev_action", None)
    if prev is not None:  # for models whose latent carries the previous action
        out["prev_action"] = torch.as_tensor(prev, dtype=torch.float32).reshape(len(obs), m)
    return out


def data_fingerprint(data: Mapping[str, torch.Tensor], dataset: Any) -> str:
    """A short BLAKE2b digest that tells one dataset from another of the same size: its length,
    env id, array shapes and dtypes, and a fixed sample of rows of every array.

    Cheap on any size (at most :data:`_FINGERPRINT_ROWS` rows per array are read, so a
    memory-mapped dataset is not paged in); two datasets that differ only in rows outside the
    sample get the same digest.

    :param data: the tensors of :func:`dataset_tensors`
    :param dataset: the dataset they came from (its ``env_id``)
    :return: 16 hex digits
    """
    h = hashlib.blake2b(digest_size=8)
    n = len(data["obs"])
    h.update(f"{n}|{getattr(dataset, 'env_id', None)}".encode())
    rows = torch.linspace(0, n - 1, min(n, _FINGERPRINT_ROWS)).round().long().unique()
    for key in sorted(data):
        x = data[key]
        h.update(f"|{key}:{tuple(x.shape)}:{x.dtype}".encode())
        h.update(x[rows].contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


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


def data_spec(dataset: Any) -> dict[str, Any] | None:
    """What a model trained on ``dataset`` is for: base env id and action space (JSON)."""
    from ccmbrl.data import space_to_json

    space = getattr(dataset, "action_space", None)
    env_id = getattr(dataset, "env_id", None)
    meta = getattr(dataset, "meta", None) or {}
    base = meta.get("base_env_id") if isinstance(meta, Mapping) else None
    base = base or base_env_id(env_id, default=None)
    if space is None and base is None:
        return None
    try:
        space_json = None if space is None else space_to_json(space)
    except TypeError:
        space_json = None
    dt = meta.get("dt") if isinstance(meta, Mapping) else None
    return {"env_id": env_id, "base_env_id": base, "action_space": space_json, "dt": dt}


def env_spec(env: gym.Env) -> dict[str, Any]:
    """What a model for ``env`` is for, in the form of :func:`data_spec`: base env id, action
    space and time step (the task's ``dt`` attribute), to compare with ``model.trained_on``.

    :param env: a (pixel) Gymnasium env
    :return: ``{"env_id", "base_env_id", "action_space", "dt"}``
    """
    from ccmbrl.data import space_to_json
    from ccmbrl.tasks import TASKS

    spec = env.spec
    base = base_env_id(env, default=None)
    task = TASKS.get(base or "")
    try:
        space = space_to_json(env.action_space)
    except TypeError:
        space = None
    return {
        "env_id": None if spec is None else spec.id,
        "base_env_id": base,
        "action_space": space,
        "dt": None if task is None else task.env_dt(env),
    }


#: What :func:`spec_mismatch` compares, with the words its messages use.
_SPEC_KEYS = (("base_env_id", "env"), ("action_space", "action space"), ("dt", "time step"))


def spec_mismatch(
    trained_on: Mapping[str, Any] | None, spec: Mapping[str, Any] | None
) -> tuple[str, str, Any, Any] | None:
    """The first fact in which ``spec`` differs from ``trained_on``, or ``None`` when they agree
    (a fact missing on either side is not compared).

    :param trained_on: a model's ``trained_on`` (or any spec of :func:`data_spec` form)
    :param spec: the spec to check, from :func:`data_spec` or :func:`env_spec`
    :return: ``(key, words, old, new)``, e.g. ``("dt", "time step", 0.1, 0.05)``
    """
    if not isinstance(trained_on, Mapping) or not isinstance(spec, Mapping):
        return None
    for key, what in _SPEC_KEYS:
        old, new = trained_on.get(key), spec.get(key)
        if old is not None and new is not None and old != new:
            return key, what, old, new
    return None


def check_compatible(model: WorldModel, spec: dict[str, Any] | None) -> None:
    """Refuse data of another env than the data ``model`` was trained on (``model.trained_on``).

    :param model: the model (its ``trained_on``; ``None`` accepts any data)
    :param spec: the dataset's :func:`data_spec`
    """
    found = spec_mismatch(getattr(model, "trained_on", None), spec)
    if found is not None:
        _, what, old, new = found
        raise ValueError(
            f"the model was trained on data of {what} {old!r} but this dataset's {what} is "
            f"{new!r}: build a model for this env (e.g. E2C.for_env(...)), or set "
            "model.trained_on = None to fine-tune across envs on purpose"
        )


def check_dataset_env(dataset: Any, env: str | gym.Env) -> None:
    """Refuse a dataset recorded on another base env than ``env`` (e.g. MountainCar data for an
    Acrobot agent: same spaces, other dynamics). A dataset that names no env is accepted.

    :param dataset: a :class:`~ccmbrl.data.TransitionDataset`
    :param env: the env (or its id, pixel or base) the data is meant for
    """
    want = base_env_id(env, default=None)
    spec = data_spec(dataset)
    have = None if spec is None else spec.get("base_env_id")
    if want is not None and have is not None and want != have:
        raise ValueError(
            f"the dataset was recorded on {have!r} (env id {spec.get('env_id')!r}) but is given "
            f"for {want!r}: collect data on {want!r} (ccmbrl.data.collect), or pass an env of "
            f"{have!r}"
        )
