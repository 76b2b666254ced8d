"""Checkpoints of :func:`ccmbrl.training.fit`: the training state saved after every epoch,
``resume=`` (put it back, so the run goes on as if never interrupted) and ``init_from=``."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from typing import Any

import torch

from ccmbrl.models.base import MODELS, WorldModel
from ccmbrl.models.checkpoint import read_checkpoint


def training_state(
    epoch: int,
    n_updates: int,
    history: list[dict[str, float]],
    settings: dict[str, Any],
    optimizer: torch.optim.Optimizer,
    gen: torch.Generator,
    device: torch.device,
    plugins: list[Callable],
) -> dict[str, Any]:
    """All ``resume`` needs after ``epoch``: counters, history, settings, optimiser, RNGs, plugins.

    :param epoch: the epoch just finished
    :param n_updates: optimiser steps so far
    :param history: the per-epoch metrics so far
    :param settings: the run's settings (a resume must match them)
    :param optimizer: the optimiser
    :param gen: the shuffling generator
    :param device: the training device (its CUDA RNG is saved too)
    :param plugins: the loss plugins
    :return: tensors and plain values, for ``model.save(..., training_state=...)``
    """
    return {
        "epoch": epoch,
        "n_updates": n_updates,
        "history": history,
        "settings": settings,
        "optimizer": optimizer.state_dict(),
        "rng": _rng_state(gen, device),
        "plugins": [_plugin_state(p) for p in plugins],
    }


def _rng_state(gen: torch.Generator, device: torch.device) -> dict[str, Any]:
    state = {"shuffle": gen.get_state(), "torch": torch.get_rng_state()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _plugin_config(plugin: Any) -> dict[str, Any]:
    """What a plugin is, for ``resume`` to compare: its type and, where it has ``config()``,
    its settings (e.g. β and the criterion of a ``ControllabilityLoss``)."""
    config = plugin.config() if callable(getattr(plugin, "config", None)) else {}
    return {"type": f"{type(plugin).__module__}.{type(plugin).__qualname__}", "config": config}


def _plugin_state(plugin: Any) -> dict[str, Any]:
    """A plugin's identity (:func:`_plugin_config`) and state: its ``state_dict()``, else its
    plain-valued attributes (e.g. auto-β)."""
    out = _plugin_config(plugin)
    if callable(getattr(plugin, "state_dict", None)):
        return {**out, "state_dict": plugin.state_dict()}
    attrs = getattr(plugin, "__dict__", {})
    plain = (bool, int, float, str, type(None))
    return {**out, "attrs": {k: v for k, v in attrs.items() if isinstance(v, plain)}}


#: How a resume refusal names each setting of :func:`ccmbrl.training.fit`.
_SETTING_WORDS = {"data": "dataset fingerprint"}


def _check_same_run(
    path: Any, state: dict[str, Any], settings: dict[str, Any], plugins: list[Any]
) -> None:
    """Refuse a resume with other data, settings or plugins than the checkpoint's, naming them.

    Settings a checkpoint predates (it lacks the key) are not compared."""
    saved = state["settings"]
    changed = {k: (saved[k], v) for k, v in settings.items() if k in saved and saved[k] != v}
    if changed:
        diff = ", ".join(
            f"{_SETTING_WORDS.get(k, k)}: saved {a!r}, now {b!r}" for k, (a, b) in changed.items()
        )
        what = "another dataset" if {"data", "n"} & set(changed) else "other settings"
        raise ValueError(
            f"cannot resume from {str(path)!r} with {what} ({diff}): resume with the "
            "interrupted run's dataset and settings (or start afresh with init_from=)"
        )
    if len(state["plugins"]) != len(plugins):
        raise ValueError(
            f"{str(path)!r} was written with {len(state['plugins'])} plugins, not "
            f"{len(plugins)}: resume with the same plugins"
        )
    for i, (plugin, saved_plugin) in enumerate(zip(plugins, state["plugins"])):
        if "type" not in saved_plugin:  # a checkpoint from before plugins were recorded
            continue
        now = _plugin_config(plugin)
        if saved_plugin["type"] != now["type"]:
            raise ValueError(
                f"{str(path)!r} was written with plugin {i} of type {saved_plugin['type']}, not "
                f"{now['type']}: resume with the same plugins, in the same order"
            )
        old = saved_plugin.get("config") or {}
        diff = {k: (old.get(k), v) for k, v in now["config"].items() if old.get(k) != v}
        if diff:
            text = ", ".join(f"{k}: saved {a!r}, now {b!r}" for k, (a, b) in diff.items())
            name = type(plugin).__name__
            raise ValueError(
                f"cannot resume from {str(path)!r} with plugin {i} ({name}) set differently "
                f"({text}): resume with the interrupted run's plugin settings, or start a new "
                "run (fine-tune from the checkpoint with init_from=)"
            )


def read_resume(resume: str | os.PathLike, model: WorldModel) -> dict[str, Any]:
    path, payload = read_checkpoint(resume)
    state = payload.get("training_state")
    if not isinstance(state, dict):
        raise ValueError(
            f"{str(path)!r} holds a model but no training state (it was not written by "
            "fit(checkpoint=...)): fine-tune from it with init_from= instead of resume="
        )
    name = next((k for k, v in MODELS.items() if v is type(model)), None)
    if payload["class"] != name or json.loads(payload["config"]) != json.loads(
        json.dumps(model.config())
    ):
        raise ValueError(
            f"{str(path)!r} is a checkpoint of {payload['class']}{payload['config']} but the model "
            f"is {type(model).__name__}{json.dumps(model.config())}: resume with the same model"
        )
    return {"path": path, "state": state, "state_dict": payload["state_dict"]}


def restore(
    resumed: dict[str, Any],
    resume: str | os.PathLike,
    model: WorldModel,
    optimizer: torch.optim.Optimizer,
    gen: torch.Generator,
    plugins: list[Callable],
    settings: dict[str, Any],
    device: torch.device,
) -> tuple[list[dict[str, float]], int, int]:
    """Put the model, optimiser, RNGs and plugins back as they were after the saved epoch."""
    state, path = resumed["state"], resumed["path"]
    try:
        _check_same_run(path, state, settings, plugins)
        model.load_state_dict(resumed["state_dict"])
        model.to(device)
        optimizer.load_state_dict(state["optimizer"])
        gen.set_state(state["rng"]["shuffle"])
        torch.set_rng_state(state["rng"]["torch"])
        if device.type == "cuda" and "cuda" in state["rng"]:
            torch.cuda.set_rng_state(state["rng"]["cuda"], device)
        for plugin, saved_plugin in zip(plugins, state["plugins"]):
            if "state_dict" in saved_plugin:
                plugin.load_state_dict(saved_plugin["state_dict"])
            for k, v in saved_plugin.get("attrs", {}).items():
                setattr(plugin, k, v)
        history = [dict(h) for h in state["history"]]
        return history, int(state["n_updates"]), int(state["epoch"]) + 1
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(
            f"{str(resume)!r} has a damaged training state ({type(e).__name__}: {e}): start "
            "afresh, or fine-tune from it with init_from="
        ) from None


def load_init(model: WorldModel, init_from: str | os.PathLike | WorldModel) -> None:
    src = init_from if isinstance(init_from, WorldModel) else WorldModel.load(init_from)
    if type(src) is not type(model) or src.config() != model.config():
        raise ValueError(
            f"init_from holds {type(src).__name__}{src.config()} but the model is "
            f"{type(model).__name__}{model.config()}: fine-tune from a model of the same config"
        )
    model.load_state_dict(src.state_dict())
    if getattr(src, "trained_on", None) is not None:
        model.trained_on = src.trained_on
