"""The one training loop, ``fit(model, dataset, plugins=[...])``: agent, CLI and sweep use it.

``fit`` reads top to bottom; what it checks at its seams (dataset tensors, the model's loss) is
in :mod:`ccmbrl._training_inputs`, and its checkpoints (resume, init_from) in
:mod:`ccmbrl._training_state`.
"""

from __future__ import annotations

import math
import numbers
import os
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.logger import Image, Logger
from stable_baselines3.common.utils import configure_logger
from tqdm.auto import tqdm

from ccmbrl._training_inputs import (
    NonFiniteLossError,
    check_compatible,
    check_dataset_env,
    data_fingerprint,
    data_spec,
    dataset_tensors,
    model_loss,
)
from ccmbrl._training_state import load_init, read_resume, restore, training_state
from ccmbrl.models.base import WorldModel

__all__ = [
    "NonFiniteLossError",
    "check_dataset_env",
    "dataset_tensors",
    "evaluate",
    "fit",
    "model_loss",
    "sequence_windows",
]

#: Formats that cannot show images (SB3 raises on them otherwise).
_NO_IMAGE_FORMATS = ("stdout", "log", "json", "csv")

#: How torch's errors about NaN/inf values read ("non-finite values", "contains nan", "inf").
_NUMERIC_WORDS = re.compile(r"\bnan\b|\binf\b|finite")


def _is_numeric_failure(err: RuntimeError) -> bool:
    """A linear-algebra failure or a torch error about NaN/inf values (not, e.g., a shape bug)."""
    text = str(err).lower()
    return isinstance(err, torch.linalg.LinAlgError) or bool(_NUMERIC_WORDS.search(text))


def _whole(value: Any, name: str, example: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}={value!r} must be a whole number >= 1, e.g. {example}")
    return int(value)


def _image_grid(model: WorldModel, batch: Mapping[str, torch.Tensor]) -> np.ndarray:
    """Rows: o_t, reconstruction, o_{t+1}, one-step prediction (last frame), as a uint8 HW array
    (a model with a decoder only: ``fit`` checks ``model.has_decoder``)."""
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
    grid = (grid.clamp(0, 1) * 255).round().to(torch.uint8).cpu().numpy()
    return _label_rows(grid, ["o_t", "recon", "o_t+1", "pred"])


def _label_rows(grid: np.ndarray, labels: list[str], margin: int = 44) -> np.ndarray:
    """The grid with a white left margin naming each of its equal-height rows."""
    import cv2

    h = grid.shape[0] // len(labels)
    out = np.full((grid.shape[0], margin + grid.shape[1]), 255, np.uint8)
    out[:, margin:] = grid
    for i, label in enumerate(labels):
        y = i * h + h // 2 + 4
        cv2.putText(out, label, (2, y), cv2.FONT_HERSHEY_SIMPLEX, 0.33, 0, 1, cv2.LINE_AA)
    return out


def sequence_windows(model: WorldModel, dataset: Any) -> torch.Tensor | None:
    """The training windows of a model that trains on sequences, or ``None`` for transitions.

    :param model: the world model (its ``sequence_length``; ``None`` trains on transitions)
    :param dataset: the training data (a :class:`~ccmbrl.data.TransitionDataset`)
    :return: int64 row indices ``(W, sequence_length)`` (:meth:`TransitionDataset.sequences`),
        or ``None``
    """
    length = getattr(model, "sequence_length", None)
    if length is None:
        return None
    if not callable(getattr(dataset, "sequences", None)):
        raise TypeError(
            f"{type(model).__name__} trains on sequences (sequence_length={length!r}) but "
            f"{type(dataset).__name__} has no sequences(length): pass a ccmbrl TransitionDataset "
            "collected along trajectories (collect(env, n, sampler='rollout'))"
        )
    return dataset.sequences(int(length))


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
    resume: str | os.PathLike | None = None,
    callback: Callable[[int, dict[str, float], WorldModel], bool | None] | None = None,
    logger: Logger | None = None,
    dump_logs: bool | None = None,
    max_grad_norm: float | None = None,
    log_images: bool = True,
    verbose: int = 0,
) -> list[dict[str, float]]:
    """Train ``model`` on ``dataset`` with Adam on shuffled mini-batches, plus loss plugins.

    A NaN/inf loss or gradient, or a linear-algebra failure inside the step (which too large
    a step makes), raises :class:`NonFiniteLossError` naming ``lr``; the model keeps its last good
    parameters.

    Each step: ``loss, info = model.loss(batch)``; each plugin adds ``plugin(model, batch, z)``
    (``z = info["_z"]``, the encoder means); the sum is minimised, and after the optimiser step
    every plugin with an ``after_step(model)`` method gets it called (auto-β's dual update).
    Every info item is averaged per epoch, returned, and logged with SB3's logger (``train/*``,
    ``controllability/*``, plus reconstruction and prediction images for a model with a decoder).

    A model with a ``sequence_length`` ``L`` (a recurrent model) gets batches of windows of
    ``L`` consecutive transitions instead, every field shaped ``(B, L, ...)``: an epoch is one
    pass over the dataset's windows (:func:`sequence_windows`), ``batch_size`` counts windows.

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
    :param checkpoint: file the model is saved to (atomically) after every epoch, with all
        ``resume`` needs: optimiser state, epoch and update counters, RNG states, plugin state
        and the history so far (it also loads as a model with ``WorldModel.load``)
    :param init_from: a saved model's path, or a model, to fine-tune from (same class and config)
    :param resume: a ``checkpoint`` file of an interrupted run of the same call: training goes on
        after its last finished epoch and reaches the weights the uninterrupted run would have
        (same seed, CPU); the returned history includes the earlier epochs. Another dataset
        (its size and a fingerprint of a sample of its rows), other settings, or plugins of
        another type or configuration (``plugin.config()``, e.g. β) are refused, naming the
        difference. ``checkpoint`` defaults to this file
    :param callback: ``callback(epoch, metrics, model)`` after every epoch; ``False`` stops
        training. A callback with an ``epoch_metrics(epoch, model) -> dict`` method also has those
        figures logged and kept in the history (e.g. :class:`ccmbrl.evaluation.ProbeCallback`)
    :param logger: an SB3 ``Logger`` to record into (e.g. the agent's own)
    :param dump_logs: dump the logger after each epoch (default: only when fit made the logger)
    :param max_grad_norm: clip the gradient norm to this positive value (``None``: no clipping)
    :param log_images: log reconstruction and prediction images each epoch (image models with
        a decoder only: a decoder-free model, ``model.has_decoder`` false, trains without them)
    :param verbose: 1 also prints the per-epoch table to stdout
    :return: one dict per epoch with ``epoch``, ``train/n_updates``, ``time/samples_per_s`` and the
        mean of every info item
    """
    if not isinstance(model, WorldModel):
        raise TypeError(f"model={model!r} is not a ccmbrl WorldModel")
    epochs = _whole(epochs, "epochs", "epochs=20")
    batch_size = _whole(batch_size, "batch_size", "batch_size=256")
    if isinstance(lr, bool) or not isinstance(lr, numbers.Real) or not 0.0 < lr < math.inf:
        raise ValueError(f"lr={lr!r} must be a finite number > 0, e.g. lr=3e-4 (the paper's)")
    if max_grad_norm is not None and (
        isinstance(max_grad_norm, bool)
        or not isinstance(max_grad_norm, numbers.Real)
        or not 0.0 < max_grad_norm < math.inf
    ):
        raise ValueError(
            f"max_grad_norm={max_grad_norm!r} must be a finite number > 0 (a negative maximum "
            "flips the gradient, 0 stops learning): pass e.g. max_grad_norm=10, or None"
        )
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise TypeError(f"seed={seed!r} must be an integer or None")
    if resume is not None and init_from is not None:
        raise ValueError(
            "pass resume= (continue an interrupted run) or init_from= (fine-tune), not both"
        )
    plugins = list(plugins) if isinstance(plugins, Iterable) else [plugins]
    for p in plugins:
        if not callable(p):
            raise TypeError(f"plugin {p!r} is not callable: a plugin is plugin(model, batch, z)")
    after_step = [p.after_step for p in plugins if callable(getattr(p, "after_step", None))]
    data = dataset_tensors(model, dataset)
    windows = sequence_windows(model, dataset)
    n = len(data["obs"]) if windows is None else len(windows)
    device = torch.device(device)
    model.to(device)
    if init_from is not None:
        load_init(model, init_from)
    spec = data_spec(dataset)
    check_compatible(model, spec)
    resumed = read_resume(resume, model) if resume is not None else None
    if resumed is not None and checkpoint is None:
        checkpoint = resume
    with torch.no_grad():
        model.prepare({k: v.to(device) for k, v in data.items()})

    gen = torch.Generator()
    gen.manual_seed(int(seed) if seed is not None else int(torch.randint(2**62, ()).item()))
    if seed is not None:
        torch.manual_seed(int(seed))  # the models' reparameterisation noise
    # Adam's foreach path: fewer kernel launches per step (default on CPU in torch >= 2.x anyway)
    optimizer = torch.optim.Adam(model.parameters(), lr=float(lr), foreach=True)
    params = [p for p in model.parameters() if p.requires_grad]
    settings = {
        "n": n,
        "batch_size": batch_size,
        "lr": float(lr),
        "seed": None if seed is None else int(seed),
        "max_grad_norm": None if max_grad_norm is None else float(max_grad_norm),
        "plugins": len(plugins),
        "data": data_fingerprint(data, dataset),
    }

    own_logger = logger is None and (tensorboard_log is not None or verbose >= 1)
    if own_logger:
        logger = configure_logger(verbose, tensorboard_log, tb_log_name)
    dump_logs = own_logger if dump_logs is None else bool(dump_logs)
    image_idx = torch.randperm(n, generator=gen)[: min(8, n)]
    image_batch = {k: v[image_idx].to(device) for k, v in data.items()}

    steps_per_epoch = math.ceil(n / int(batch_size))
    history: list[dict[str, float]] = []
    n_updates, start_epoch = 0, 1
    if resumed is not None:
        history, n_updates, start_epoch = restore(
            resumed, resume, model, optimizer, gen, plugins, settings, device
        )
    model.trained_on = spec if spec is not None else getattr(model, "trained_on", None)
    backup = [torch.empty_like(p) for p in params]  # the last good parameters
    saved = False
    bar = tqdm(
        total=int(epochs) * steps_per_epoch,
        initial=min(start_epoch - 1, int(epochs)) * steps_per_epoch,
        disable=not progress_bar,
        desc="fit",
        unit="step",
    )
    model.train()
    try:
        for epoch in range(start_epoch, int(epochs) + 1):
            t0, sums, seen = time.perf_counter(), {}, 0
            perm = torch.randperm(n, generator=gen)
            for start in range(0, n, int(batch_size)):
                idx = perm[start : start + int(batch_size)]
                if windows is not None:  # rows (B, L) of B windows
                    idx = windows[idx]
                # uint8 gathered per batch; the model converts to float inside (no float copy of N)
                batch = {k: v[idx].to(device, non_blocking=True) for k, v in data.items()}
                optimizer.zero_grad(set_to_none=True)
                try:
                    loss, info, z = model_loss(model, batch)
                    for plugin in plugins:
                        p_loss, p_info = plugin(model, batch, z)
                        loss = loss + p_loss
                        info.update(p_info)
                    info["train/loss"] = loss.item()
                    info["train/grad_norm"] = float("nan")
                    if math.isfinite(info["train/loss"]):
                        loss.backward()
                        clip = float("inf") if max_grad_norm is None else float(max_grad_norm)
                        grad_norm = torch.nn.utils.clip_grad_norm_(params, clip)
                        info["train/grad_norm"] = grad_norm.item()
                except RuntimeError as err:  # torch.linalg.LinAlgError is one
                    if not _is_numeric_failure(err):
                        raise
                    first = (str(err).strip().splitlines() or [""])[0]
                    raise NonFiniteLossError(
                        f"the loss could not be computed at epoch {epoch}, update "
                        f"{n_updates + 1} ({type(err).__name__}: {first}): the model's outputs "
                        f"hold NaN/inf values, as too large a step makes them; the model keeps "
                        f"its last good parameters: lower lr={lr!r} (e.g. lr=3e-4), or β, or "
                        "pass max_grad_norm"
                    ) from None
                if not (
                    math.isfinite(info["train/loss"]) and math.isfinite(info["train/grad_norm"])
                ):
                    terms = ", ".join(f"{k}={v:.4g}" for k, v in info.items())
                    raise NonFiniteLossError(
                        f"non-finite loss or gradient at epoch {epoch}, update {n_updates + 1} "
                        f"({terms}); the model keeps its last good parameters: lower "
                        f"lr={lr!r} or β, or pass max_grad_norm"
                    )
                torch._foreach_copy_(backup, [p.detach() for p in params])
                optimizer.step()
                if not all(torch.isfinite(p).all() for p in params):
                    with torch.no_grad():
                        torch._foreach_copy_(params, backup)
                    raise NonFiniteLossError(
                        f"the parameters became NaN or inf at epoch {epoch}, update "
                        f"{n_updates + 1} (loss {info['train/loss']:.4g}, grad norm "
                        f"{info['train/grad_norm']:.4g}); the model keeps its last good "
                        f"parameters: lower lr={lr!r}, or pass max_grad_norm"
                    )
                for hook in after_step:  # e.g. auto-β's dual update, once the step is taken
                    hook(model)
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
            extra = getattr(callback, "epoch_metrics", None)
            if extra is not None:  # e.g. latent probes: logged and kept with the epoch's figures
                model.eval()
                metrics.update(extra(epoch, model))
                model.train()
            history.append(metrics)
            if logger is not None:
                for k, v in metrics.items():
                    if k != "epoch":
                        logger.record(k, v)
                logger.record("train/epoch", epoch)
                if log_images and len(model.obs_shape) == 3 and model.has_decoder:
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
                state = training_state(
                    epoch, n_updates, history, settings, optimizer, gen, device, plugins
                )
                model.save(checkpoint, training_state=state)
                saved = True
            if callback is not None and callback(epoch, metrics, model) is False:
                break
        if resumed is not None and checkpoint is not None and not saved:
            # resumed from a finished run: still leave a checkpoint where one was asked for
            model.save(checkpoint, training_state=resumed["state"])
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

    Plugins are called on a copy-free batch as in :func:`fit`; their losses are not used, and no
    ``after_step`` hook runs (an auto-β plugin's β is left unchanged).

    :param model: a world model
    :param dataset: a :class:`~ccmbrl.data.TransitionDataset` matching the model
    :param plugins: plugins whose info to include (e.g. ``ControllabilityLoss(beta=0)``)
    :param batch_size: evaluation batch size
    :param seed: seeds the model's sampling noise
    :return: per-sample means of every info item (held-out losses, ``controllability/*``); per
        window for a model with a ``sequence_length`` (batches of windows, as in :func:`fit`)
    """
    data = dataset_tensors(model, dataset)
    windows = sequence_windows(model, dataset)
    n = len(data["obs"]) if windows is None else len(windows)
    device = model.device
    was_training = model.training
    model.eval()
    if seed is not None:
        torch.manual_seed(int(seed))
    sums: dict[str, float] = {}
    for start in range(0, n, int(batch_size)):
        rows = slice(start, start + int(batch_size))
        idx = rows if windows is None else windows[rows]
        batch = {k: v[idx].to(device) for k, v in data.items()}
        with torch.no_grad():  # torch.func Jacobians still work inside no_grad
            _, info, z = model_loss(model, batch)
            for plugin in plugins:
                info.update(plugin(model, batch, z)[1])
        for k, v in info.items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(batch["obs"])  # rows or windows
    model.train(was_training)
    return {k: v / n for k, v in sums.items()}
