"""Latent probes: does a model's latent hold the true state? The first diagnostic to look at.

A model whose latent does not encode the velocity cannot swing the pendulum up, whatever the
planner (measured: docs/why-control.md). :func:`probe_r2` fits a least-squares map from latents
to the true state's features on one half of a dataset and reports the held-out R² per component;
``quadratic=True`` adds the latents' pairwise products (a frame-difference latent holds θ̇ as
``e × Δe``, which no linear map reads). :class:`ProbeCallback` logs it to TensorBoard while
:func:`ccmbrl.training.fit` runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ccmbrl.models.base import WorldModel
from ccmbrl.tasks import TASKS

__all__ = ["ProbeCallback", "probe_r2", "state_feature_names", "state_features"]


def state_features(states: np.ndarray, base_id: str | None) -> np.ndarray:
    """True states with each angle replaced by (cos θ, sin θ), so a probe can fit them.

    :param states: ``(..., d)``
    :param base_id: base env id (its task's ``angle_indices``)
    :return: ``(..., d + #angles)``
    """
    states = np.asarray(states, dtype=np.float64)
    task = TASKS.get(base_id or "")
    angles = task.angle_indices if task is not None else ()
    cols = []
    for i in range(states.shape[-1]):
        if i in angles:
            cols += [np.cos(states[..., i]), np.sin(states[..., i])]
        else:
            cols.append(states[..., i])
    return np.stack(cols, -1)


def state_feature_names(d: int, base_id: str | None) -> list[str]:
    """Names of :func:`state_features`' columns (``cos_x0``, ``sin_x0``, ``x1``, …).

    :param d: state size
    :param base_id: base env id
    :return: names
    """
    task = TASKS.get(base_id or "")
    angles = task.angle_indices if task is not None else ()
    names: list[str] = []
    for i in range(d):
        names += [f"cos_x{i}", f"sin_x{i}"] if i in angles else [f"x{i}"]
    return names


def _latents(model: WorldModel, obs: torch.Tensor, batch: int = 1024) -> np.ndarray:
    with torch.no_grad():
        zs = [model.encode(obs[i : i + batch]).mean for i in range(0, len(obs), batch)]
    return torch.cat(zs).double().cpu().numpy()


def probe_r2(
    model: WorldModel,
    dataset: Any,
    *,
    quadratic: bool = True,
    max_samples: int = 4096,
    base_id: str | None = None,
) -> dict[str, float]:
    """Held-out R² of a least-squares probe from the encoder means to the true state features.

    The first half of (up to ``max_samples``) transitions fits the probe, the second half scores
    it; 1 is perfect, 0 no better than the mean.

    :param model: the world model
    :param dataset: a ``TransitionDataset`` with ``state``
    :param quadratic: add the latents' pairwise products to the probe's features
    :param max_samples: transitions used (the leading ones)
    :param base_id: base env id (default: the dataset's ``meta["base_env_id"]``)
    :return: ``{"probe/r2_<feature>": R², ...}``
    """
    states = getattr(dataset, "state", None)
    if states is None:
        raise ValueError("the dataset has no true states: collect it with ccmbrl.data.collect")
    n = min(len(dataset), int(max_samples))
    if n < 8:
        raise ValueError(f"the dataset has {n} transitions: a probe needs at least 8")
    base = base_id or (getattr(dataset, "meta", None) or {}).get("base_env_id")
    z = _latents(model, torch.as_tensor(dataset.obs[:n]))
    if quadratic:
        z = np.concatenate([z, (z[:, :, None] * z[:, None, :]).reshape(n, -1)], 1)
    X = np.concatenate([z, np.ones((n, 1))], 1)
    states = np.asarray(states[:n])
    Y = state_features(states, base)
    half = n // 2
    w, *_ = np.linalg.lstsq(X[:half], Y[:half], rcond=None)
    resid = Y[half:] - X[half:] @ w
    r2 = 1.0 - resid.var(0) / np.maximum(Y[half:].var(0), 1e-12)
    names = state_feature_names(states.shape[-1], base)
    return {f"probe/r2_{name}": float(v) for name, v in zip(names, r2)}


class ProbeCallback:
    """A :func:`ccmbrl.training.fit` callback that logs :func:`probe_r2` every ``every`` epochs.

    :param dataset: held-out ``TransitionDataset`` with true states
    :param logger: an SB3 logger (``fit``'s ``logger``); ``None`` only stores the figures
    :param every: epochs between probes
    :param quadratic: see :func:`probe_r2`
    :param dump: dump the logger at the epoch's update count after recording (``fit`` dumps its
        own records before it calls the callback; pass ``True`` when ``fit`` owns the logger)
    """

    def __init__(
        self,
        dataset: Any,
        logger: Any = None,
        every: int = 1,
        quadratic: bool = True,
        dump: bool = False,
    ) -> None:
        if isinstance(every, bool) or not isinstance(every, int) or every < 1:
            raise ValueError(f"every={every!r} must be a positive integer number of epochs")
        self.dataset, self.logger, self.every, self.quadratic = dataset, logger, every, quadratic
        self.dump = bool(dump)
        self.history: list[dict[str, float]] = []

    def __call__(self, epoch: int, metrics: dict[str, float], model: WorldModel) -> None:
        """Probe the model after an epoch (called by ``fit``).

        :param epoch: the epoch just finished
        :param metrics: the epoch's metrics
        :param model: the model
        """
        if epoch % self.every:
            return
        was_training = model.training
        model.eval()
        r2 = probe_r2(model, self.dataset, quadratic=self.quadratic)
        model.train(was_training)
        self.history.append({"epoch": float(epoch), **r2})
        if self.logger is not None:
            for key, value in r2.items():
                self.logger.record(key, value)
            if self.dump:
                self.logger.dump(step=int(metrics.get("train/n_updates", epoch)))
