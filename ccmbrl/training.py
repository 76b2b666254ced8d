"""The one training loop, ``fit(model, dataset, plugins=[...])``: agent, CLI and sweep use it."""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import Image, Logger
from stable_baselines3.common.utils import configure_logger
from tqdm.auto import tqdm

from ccmbrl._atomic import atomic_open
from ccmbrl.models.base import WorldModel, space_action_dim, to_model_action

#: Formats that cannot show images (SB3 raises on them otherwise).
_NO_IMAGE_FORMATS = ("stdout", "log", "json", "csv")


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
    return {"obs": obs, "next_obs": next_obs, "action": action}


def _load_init(model: WorldModel, init_from: str | os.PathLike | WorldModel) -> None:
    src = init_from if isinstance(init_from, WorldModel) else WorldModel.load(init_from)
    if type(src) is not type(model) or src.config() != model.config():
        raise ValueError(
            f"init_from holds {type(src).__name__}{src.config()} but the model is "
            f"{type(model).__name__}{model.config()}: fine-tune from a model of the same config"
        )
    model.load_state_dict(src.state_dict())


def _image_grid(model: WorldModel, batch: Mapping[str, torch.Tensor]) -> np.ndarray:
    """Rows: o_t, reconstruction, o_{t+1}, one-step prediction (last frame), as a uint8 HW array."""
    with torch.no_grad():
        z = model.encode(batch["obs"]).loc
        recon = model.decode(z)
        pred = model.decode(model.transition(z, batch["action"]))
    rows = [
        model.preprocess(batch["obs"])[:, -1],
        recon[:, -1],
        model.preprocess(batch["next_obs"])[:, -1],
        pred[:, -1],
    ]
    grid = torch.cat([torch.cat(list(r), dim=1) for r in rows], dim=0)
    return (grid.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()


def fit(
    model: WorldModel,
    dataset: Any,
    *,
    plugins: Sequence[Callable] = (),
    epochs: int = 20,
    batch_size: int = 256,
    lr: float = 3e-4,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    tensorboard_log: str | None = None,
    tb_log_name: str = "E2C",
    progress_bar: bool = False,
    checkpoint: str | os.PathLike | None = None,
    init_from: str | os.PathLike | WorldModel | None = None,
    callback: Callable[[int, dict[str, float], WorldModel], bool | None] | None = None,
    logger: Logger | None = None,
    dump_logs: bool | None = None,
    max_grad_norm: float | None = None,
    log_images: bool = True,
    verbose: int = 0,
) -> list[dict[str, float]]:
    """Train ``model`` on ``dataset`` with Adam on shuffled mini-batches, plus loss plugins.

    Each step: ``loss, info = model.loss(batch)``; each plugin adds ``plugin(model, batch, z)``
    (``z = info["_z"]``, the encoder means); the sum is minimised. Every info item is averaged
    per epoch, returned, and logged with SB3's logger (``train/*``, ``controllability/*``, plus
    reconstruction and prediction images).

    :param model: the world model (moved to ``device``; left in eval mode)
    :param dataset: a :class:`~ccmbrl.data.TransitionDataset` matching the model
    :param plugins: loss plugins, e.g. ``[ControllabilityLoss(beta=0.5)]``
    :param epochs: passes over the dataset
    :param batch_size: mini-batch size (the last, smaller batch of an epoch is kept)
    :param lr: Adam learning rate
    :param seed: seeds the shuffling and the model's sampling noise (same seed, same result on CPU)
    :param device: training device
    :param tensorboard_log: folder for a new SB3 run ``<tensorboard_log>/<tb_log_name>_<N>``
        (ignored when ``logger`` is given)
    :param tb_log_name: run name prefix
    :param progress_bar: show a tqdm bar over the steps
    :param checkpoint: file the model is saved to (atomically) after every epoch
    :param init_from: a saved model's path, or a model, to fine-tune from (same class and config)
    :param callback: ``callback(epoch, metrics, model)`` after every epoch; ``False`` stops training
    :param logger: an SB3 ``Logger`` to record into (e.g. the agent's own)
    :param dump_logs: dump the logger after each epoch (default: only when fit made the logger)
    :param max_grad_norm: clip the gradient norm to this value (``None``: no clipping)
    :param log_images: log reconstruction and prediction images each epoch
    :param verbose: 1 also prints the per-epoch table to stdout
    :return: one dict per epoch with ``epoch``, ``train/n_updates``, ``time/samples_per_s`` and the
        mean of every info item
    """
    if not isinstance(model, WorldModel):
        raise TypeError(f"model={model!r} is not a ccmbrl WorldModel")
    if int(epochs) < 1 or int(batch_size) < 1:
        raise ValueError(f"epochs={epochs} and batch_size={batch_size} must be >= 1")
    if not float(lr) > 0.0:
        raise ValueError(f"lr={lr} must be > 0 (the paper uses 3e-4 for the pendulum)")
    plugins = list(plugins) if isinstance(plugins, Iterable) else [plugins]
    for p in plugins:
        if not callable(p):
            raise TypeError(f"plugin {p!r} is not callable: a plugin is plugin(model, batch, z)")
    data = dataset_tensors(model, dataset)
    n = len(data["obs"])
    device = torch.device(device)
    model.to(device)
    if init_from is not None:
        _load_init(model, init_from)

    gen = torch.Generator()
    gen.manual_seed(int(seed) if seed is not None else int(torch.randint(2**62, ()).item()))
    if seed is not None:
        torch.manual_seed(int(seed))  # the models' reparameterisation noise
    # Adam's foreach path: fewer kernel launches per step (default on CPU in torch >= 2.x anyway)
    optimizer = torch.optim.Adam(model.parameters(), lr=float(lr), foreach=True)
    params = [p for p in model.parameters() if p.requires_grad]

    own_logger = logger is None and (tensorboard_log is not None or verbose >= 1)
    if own_logger:
        logger = configure_logger(verbose, tensorboard_log, tb_log_name)
    dump_logs = own_logger if dump_logs is None else bool(dump_logs)
    image_idx = torch.randperm(n, generator=gen)[: min(8, n)]
    image_batch = {k: v[image_idx].to(device) for k, v in data.items()}

    steps_per_epoch = math.ceil(n / int(batch_size))
    history: list[dict[str, float]] = []
    n_updates = 0
    bar = tqdm(
        total=int(epochs) * steps_per_epoch, disable=not progress_bar, desc="fit", unit="step"
    )
    model.train()
    try:
        for epoch in range(1, int(epochs) + 1):
            t0, sums, seen = time.perf_counter(), {}, 0
            perm = torch.randperm(n, generator=gen)
            for start in range(0, n, int(batch_size)):
                idx = perm[start : start + int(batch_size)]
                # uint8 gathered per batch; the model converts to float inside (no float copy of N)
                batch = {k: v[idx].to(device, non_blocking=True) for k, v in data.items()}
                loss, info = model.loss(batch)
                z = info.pop("_z")
                for plugin in plugins:
                    p_loss, p_info = plugin(model, batch, z)
                    loss = loss + p_loss
                    info.update(p_info)
                info["train/loss"] = loss.item()
                info["train/grad_norm"] = float("nan")
                optimizer.zero_grad(set_to_none=True)
                if math.isfinite(info["train/loss"]):
                    loss.backward()
                    clip = float("inf") if max_grad_norm is None else float(max_grad_norm)
                    grad_norm = torch.nn.utils.clip_grad_norm_(params, clip)
                    info["train/grad_norm"] = grad_norm.item()
                if not (
                    math.isfinite(info["train/loss"]) and math.isfinite(info["train/grad_norm"])
                ):
                    terms = ", ".join(f"{k}={v:.4g}" for k, v in info.items())
                    raise NonFiniteLossError(
                        f"non-finite loss or gradient at epoch {epoch}, update {n_updates + 1} "
                        f"({terms}); the model keeps its last good parameters: lower lr or β, "
                        "or pass max_grad_norm"
                    )
                optimizer.step()
                n_updates += 1
                b = len(idx)
                seen += b
                for k, v in info.items():
                    sums[k] = sums.get(k, 0.0) + float(v) * b
                bar.update(1)
                bar.set_postfix(loss=f"{info['train/loss']:.1f}", epoch=epoch, refresh=False)
            elapsed = time.perf_counter() - t0
            metrics = {k: v / seen for k, v in sums.items()}
            metrics["epoch"] = float(epoch)
            metrics["train/n_updates"] = float(n_updates)
            metrics["time/samples_per_s"] = seen / max(elapsed, 1e-9)
            history.append(metrics)
            if logger is not None:
                for k, v in metrics.items():
                    if k != "epoch":
                        logger.record(k, v)
                logger.record("train/epoch", epoch)
                if log_images:
                    model.eval()
                    grid = _image_grid(model, image_batch)
                    model.train()
                    logger.record(
                        "train/reconstruction_prediction",
                        Image(grid, "HW"),
                        exclude=_NO_IMAGE_FORMATS,
                    )
                if dump_logs:
                    logger.dump(step=n_updates)
            if checkpoint is not None:
                model.save(checkpoint)
            if callback is not None and callback(epoch, metrics, model) is False:
                break
    finally:
        bar.close()
        model.eval()
        if own_logger and logger is not None:
            logger.close()
    return history


def evaluate(
    model: WorldModel,
    dataset: Any,
    *,
    plugins: Sequence[Callable] = (),
    batch_size: int = 1024,
    seed: int | None = 0,
) -> dict[str, float]:
    """Mean of the model's (and plugins') info items over ``dataset``, without training.

    Plugins are called on a copy-free batch as in :func:`fit`; their losses are not used, and an
    auto-β plugin's β is left unchanged.

    :param model: a world model
    :param dataset: a :class:`~ccmbrl.data.TransitionDataset` matching the model
    :param plugins: plugins whose info to include (e.g. ``ControllabilityLoss(beta=0)``)
    :param batch_size: evaluation batch size
    :param seed: seeds the model's sampling noise
    :return: per-sample means of every info item (held-out losses, ``controllability/*``)
    """
    data = dataset_tensors(model, dataset)
    n, device = len(data["obs"]), model.device
    was_training = model.training
    model.eval()
    if seed is not None:
        torch.manual_seed(int(seed))
    sums: dict[str, float] = {}
    for start in range(0, n, int(batch_size)):
        batch = {k: v[start : start + int(batch_size)].to(device) for k, v in data.items()}
        with torch.no_grad():  # torch.func Jacobians still work inside no_grad
            _, info = model.loss(batch)
            z = info.pop("_z")
            for plugin in plugins:
                saved = getattr(plugin, "beta", None)
                _, p_info = plugin(model, batch, z)
                if saved is not None:
                    plugin.beta = saved
                info.update(p_info)
        for k, v in info.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(batch["obs"])
    model.train(was_training)
    return {k: v / n for k, v in sums.items()}


def save_history(history: list[dict[str, float]], path: str | os.PathLike) -> Path:
    """Write a :func:`fit` history as JSON, atomically.

    :param history: the list :func:`fit` returned
    :param path: destination ``.json`` file
    :return: the path written
    """
    import json

    path = Path(path)
    with atomic_open(path) as f:
        json.dump(history, f, indent=1)
    return path
