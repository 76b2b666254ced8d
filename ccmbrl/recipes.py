"""The training recipe of each world model: one function that the CLI, the agent's first fit,
the benchmarks and the demo all call, so a model is trained the same way everywhere.

Each model class may declare ``train_defaults`` (epochs, batch size, learning rate, and for
decoupled models the epochs of the latent-dynamics refit); :func:`train_model` runs
:func:`ccmbrl.training.fit` with them (the caller's arguments win), then, for a model with
``fit_dynamics`` (:class:`~ccmbrl.models.FrameAE`), the decoupled refit of its dynamics on the
frozen encoder's latents, with the loss plugins applied there.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ccmbrl import training
from ccmbrl.models.base import WorldModel

__all__ = ["recipe", "train_model"]

#: Used for models that declare no ``train_defaults``.
GENERIC = {"epochs": 20, "batch_size": 256, "lr": 3e-4}


def recipe(model: WorldModel | type[WorldModel]) -> dict[str, Any]:
    """The training defaults of a model (class or instance).

    :param model: the model or its class
    :return: ``{"epochs", "batch_size", "lr", ...}``
    """
    return {**GENERIC, **dict(getattr(model, "train_defaults", {}) or {})}


def train_model(
    model: WorldModel,
    dataset: Any,
    *,
    plugins: Sequence[Any] = (),
    epochs: int | None = None,
    batch_size: int | None = None,
    lr: float | None = None,
    dynamics_epochs: int | None = None,
    refit: bool = False,
    seed: int | None = None,
    progress_bar: bool = False,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Train ``model`` on ``dataset`` with its recipe (:func:`recipe`); ``None`` keeps a default.

    :param model: the world model
    :param dataset: a ``TransitionDataset``
    :param plugins: loss plugins (for a decoupled model: applied in the dynamics refit, where
        the latent dynamics are learned)
    :param epochs: epochs of the main fit
    :param batch_size: its batch size
    :param lr: its learning rate
    :param dynamics_epochs: epochs of the decoupled dynamics refit (decoupled models only)
    :param refit: the model is already trained and this continues it on a grown dataset (the
        agent's refits): the recipe's ``refit_epochs`` / ``refit_dynamics_epochs`` apply where
        it has them (a warm-started autoencoder needs a few passes, not its first fit's 15)
    :param seed: seed of every fit
    :param progress_bar: show progress bars
    :param fit_kwargs: further :func:`ccmbrl.training.fit` arguments (``tensorboard_log``, …)
    :return: the main fit's history, followed by the refit's (prefixed ``dynamics/``)
    """
    r = recipe(model)
    if refit:
        r["epochs"] = r.get("refit_epochs", r["epochs"])
        r["dynamics_epochs"] = r.get("refit_dynamics_epochs", r.get("dynamics_epochs", 30))
    decoupled = hasattr(model, "fit_dynamics")
    history = training.fit(
        model,
        dataset,
        plugins=() if decoupled else plugins,
        epochs=r["epochs"] if epochs is None else epochs,
        batch_size=r["batch_size"] if batch_size is None else batch_size,
        lr=r["lr"] if lr is None else lr,
        seed=seed,
        progress_bar=progress_bar,
        **fit_kwargs,
    )
    if decoupled:
        n = r.get("dynamics_epochs", 30) if dynamics_epochs is None else dynamics_epochs
        inner = model.fit_dynamics(
            dataset,
            epochs=n,
            batch_size=r.get("dynamics_batch_size", 256),
            lr=r.get("dynamics_lr", 1e-3),
            plugins=plugins,
            seed=seed,
            progress_bar=progress_bar,
        )
        history += [{f"dynamics/{k}": v for k, v in h.items()} for h in inner]
    return history
