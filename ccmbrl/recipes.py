"""The training recipe of each world model: one function that the CLI, the agent's first fit,
the benchmarks and the demo all call, so a model is trained the same way everywhere.

A model declares its recipe as ordered :class:`~ccmbrl.models.base.Stage` s
(:meth:`WorldModel.recipe_stages <ccmbrl.models.WorldModel.recipe_stages>`, from its
``train_defaults``): one ``"model"`` stage for most models, ``"model"`` then ``"dynamics"`` for
a decoupled model (:class:`~ccmbrl.models.FrameAE`: the autoencoder, then the latent dynamics on
its frozen codes, with the loss plugins applied there). :func:`train_model` runs them in order
(or, with ``stages="later"``, all but the first);
:func:`fit_dynamics` is that second stage (``Stage(method="fit_dynamics")``, one of
:data:`STAGE_RUNNERS`), so the models themselves never import the trainer.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import training
from ccmbrl.data import TransitionDataset
from ccmbrl.models.base import TRAIN_DEFAULTS, Stage, WorldModel

__all__ = [
    "STAGE_RUNNERS",
    "TRAIN_MODEL_STAGES",
    "Stage",
    "fit_dynamics",
    "recipe",
    "run_stage",
    "train_model",
]

#: Used for models that declare no ``train_defaults`` (the same dict as
#: :data:`ccmbrl.models.base.TRAIN_DEFAULTS`).
GENERIC = TRAIN_DEFAULTS

#: The values of :func:`train_model`'s ``stages``: every stage of the recipe, or every stage but
#: the first.
TRAIN_MODEL_STAGES = ("all", "later")


def recipe(model: WorldModel | type[WorldModel]) -> dict[str, Any]:
    """The training defaults of a model (class or instance).

    :param model: the model or its class
    :return: ``{"epochs", "batch_size", "lr", ...}``
    """
    return {**GENERIC, **dict(getattr(model, "train_defaults", {}) or {})}


def _stages(model: WorldModel, refit: bool) -> list[Stage]:
    """``model.recipe_stages(refit=...)``, checked: a non-empty list of stages."""
    stages = model.recipe_stages(refit=refit)
    if not isinstance(stages, Sequence) or not stages:
        raise TypeError(
            f"{type(model).__name__}.recipe_stages() returned {stages!r}: return a non-empty "
            "list of ccmbrl.recipes.Stage, e.g. [Stage('model', epochs=20, batch_size=256, "
            "lr=3e-4)]"
        )
    for s in stages:
        if not isinstance(s, Stage):
            raise TypeError(
                f"{type(model).__name__}.recipe_stages() holds {s!r}, not a Stage: build each "
                "with ccmbrl.recipes.Stage(name, epochs, batch_size, lr, ...)"
            )
    names = [s.name for s in stages]
    if len(set(names)) != len(names):
        raise ValueError(
            f"{type(model).__name__}.recipe_stages() has repeated stage names {names}: give each "
            "stage its own name (it prefixes the stage's history keys)"
        )
    return list(stages)


def run_stage(
    model: WorldModel,
    stage: Stage,
    dataset: Any,
    *,
    plugins: Sequence[Any] = (),
    seed: int | None = None,
    progress_bar: bool = False,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Run one stage of a recipe with the stage's epochs, batch size and learning rate:
    :func:`ccmbrl.training.fit` on the model, the runner :data:`STAGE_RUNNERS` holds under
    ``stage.method`` (``"fit_dynamics"``: :func:`fit_dynamics`), or else the model's own method
    of that name.

    :param model: the world model
    :param stage: the stage
    :param dataset: a ``TransitionDataset``
    :param plugins: the caller's loss plugins (passed only where ``stage.plugins``)
    :param seed: seed of the stage's fit
    :param progress_bar: show a progress bar
    :param fit_kwargs: further ``fit`` arguments (passed only where ``stage.fit_kwargs``)
    :return: the stage's history (keys as the fit returns them, unprefixed)
    """
    kwargs: dict[str, Any] = {
        "epochs": stage.epochs,
        "batch_size": stage.batch_size,
        "lr": stage.lr,
        "plugins": plugins if stage.plugins else (),
        "seed": seed,
        "progress_bar": progress_bar,
        **(fit_kwargs if stage.fit_kwargs else {}),
        **({"reinit": True} if stage.reinit else {}),
    }
    if stage.method is None:
        return training.fit(model, dataset, **kwargs)
    runner = STAGE_RUNNERS.get(stage.method)
    if runner is not None:
        if callable(getattr(model, stage.method, None)):
            # the old home of a runner (FrameAE.fit_dynamics): refuse rather than pick one
            raise TypeError(
                f"{type(model).__name__} defines {stage.method}(), but recipe stage "
                f"{stage.name!r} with method={stage.method!r} runs "
                f"ccmbrl.recipes.{runner.__name__}: rename the model's method and name the new "
                "name in recipe_stages(), or delete it"
            )
        return runner(model, dataset, **kwargs)
    run = getattr(model, stage.method, None)
    if not callable(run):
        raise TypeError(
            f"{type(model).__name__} declares the recipe stage {stage.name!r} run by "
            f"{stage.method!r}, which is neither a runner of ccmbrl.recipes.STAGE_RUNNERS "
            f"({sorted(STAGE_RUNNERS)}) nor a method of the model: implement "
            f"{stage.method}(dataset, epochs=, batch_size=, lr=, plugins=, seed=, progress_bar=), "
            "or override recipe_stages()"
        )
    return run(dataset, **kwargs)


def fit_dynamics(
    model: WorldModel,
    dataset: Any,
    *,
    epochs: int = 30,
    batch_size: int = 256,
    lr: float = 1e-3,
    plugins: Sequence[Any] = (),
    seed: int | None = None,
    reinit: bool = False,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Fit a decoupled model's inner latent dynamics on its frozen encoder's codes (FrameAE's
    ``"dynamics"`` stage, ``Stage(method="fit_dynamics")``). Cheap: a refit with other loss
    plugins (a β sweep) reuses the trained encoder.

    The whole dataset is encoded once (``model.latent_transitions``); then
    :func:`ccmbrl.training.fit` trains ``model.dynamics`` (a world model on the latents) on those
    transitions, with the loss plugins (e.g. ``ControllabilityLoss``) applied to it as to any
    model.

    :param model: a model with an inner ``dynamics`` world model and
        ``latent_transitions(tensors) -> tensors``
    :param dataset: a ``TransitionDataset`` of the model's env
    :param epochs: epochs of the inner fit
    :param batch_size: its batch size
    :param lr: its learning rate
    :param plugins: loss plugins for the inner fit
    :param seed: seed of the inner fit (and of the new weights with ``reinit``)
    :param reinit: replace the inner model by a freshly initialised one
        (``model.new_dynamics()``, on the old one's device) before fitting, instead of
        continuing its weights (FrameAE's refits: docs/agent.md, "Fresh latent dynamics at
        every refit")
    :param fit_kwargs: further :func:`~ccmbrl.training.fit` arguments
    :return: the inner fit's history
    """
    inner = getattr(model, "dynamics", None)
    if not isinstance(inner, WorldModel) or not callable(
        getattr(model, "latent_transitions", None)
    ):
        raise TypeError(
            f"{type(model).__name__} is not a decoupled model: fit_dynamics needs an inner "
            "world model model.dynamics and model.latent_transitions(tensors); train the model "
            "with train_model(model, dataset) instead"
        )
    if reinit:
        if not callable(getattr(model, "new_dynamics", None)):
            raise TypeError(
                f"fit_dynamics(reinit=True) needs {type(model).__name__}.new_dynamics() -> a "
                "freshly initialised inner world model; define it, or pass reinit=False"
            )
        device = next(iter(inner.parameters()), torch.empty(0)).device
        with torch.random.fork_rng(devices=[]):
            if seed is not None:
                torch.manual_seed(seed)
            inner = model.new_dynamics().to(device)
        model.dynamics = inner
    model.eval()
    latents = model.latent_transitions(training.dataset_tensors(model, dataset))
    box = gym.spaces.Box(-np.inf, np.inf, (model.latent_dim,), np.float32)
    latent_ds = TransitionDataset.from_tensors(
        obs=latents["obs"],
        next_obs=latents["next_obs"],
        action=torch.as_tensor(dataset.action),  # env actions: fit converts them once
        reward=latents.get("reward"),
        terminated=latents.get("terminated"),
        observation_space=box,
        action_space=dataset.action_space,
    )
    history = training.fit(
        inner,
        latent_ds,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        plugins=plugins,
        seed=seed,
        log_images=False,
        **fit_kwargs,
    )
    model.eval()
    return history


#: The recipe's own stage runners, by the name a :class:`Stage`'s ``method`` gives:
#: ``runner(model, dataset, *, epochs, batch_size, lr, plugins, seed, progress_bar, **fit_kwargs)
#: -> history``. A ``method`` not found here names a method of the model itself.
STAGE_RUNNERS: dict[str, Callable[..., list[dict[str, float]]]] = {"fit_dynamics": fit_dynamics}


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
    stages: str = "all",
    seed: int | None = None,
    progress_bar: bool = False,
    **fit_kwargs: Any,
) -> list[dict[str, float]]:
    """Train ``model`` on ``dataset`` with its recipe: every stage of
    ``model.recipe_stages(refit=refit)`` in order (:func:`run_stage`), or only those after the
    first (``stages="later"``); ``None`` keeps a default.

    :param model: the world model
    :param dataset: a ``TransitionDataset``
    :param plugins: loss plugins, applied in the stages that take them (for a decoupled model:
        the dynamics stage, where the latent dynamics are learned)
    :param epochs: epochs of the first stage (the main fit)
    :param batch_size: its batch size
    :param lr: its learning rate
    :param dynamics_epochs: epochs of the stage named ``"dynamics"`` (decoupled models only)
    :param refit: the model is already trained and this continues it on a grown dataset (the
        agent's refits): the recipe's ``refit_epochs`` / ``refit_dynamics_epochs`` apply where
        it has them (a warm-started autoencoder needs a few passes, not its first fit's 15),
        and a stage with ``reinit`` starts from fresh weights (FrameAE's latent dynamics)
    :param stages: ``"all"`` (default): every stage; ``"later"``: every stage but the first, on
        the model as it is (for a decoupled model: the latent dynamics refitted on the codes of
        its current, unchanged encoder; for a one-stage model: nothing, an empty history).
        ``epochs``, ``batch_size`` and ``lr`` then set nothing; ``MPCAgent(refit_growth=...)``
        uses it to refit the first stage less often than the later ones
    :param seed: seed of every stage
    :param progress_bar: show progress bars
    :param fit_kwargs: further :func:`ccmbrl.training.fit` arguments (``tensorboard_log``, …),
        for the stages that take them (``Stage.fit_kwargs``)
    :return: the first stage's history, followed by each later stage's (keys prefixed
        ``"<stage name>/"``, e.g. ``dynamics/``); with ``stages="later"`` the later stages'
        only
    """
    if stages not in TRAIN_MODEL_STAGES:
        raise ValueError(
            f'stages={stages!r} is not one of {list(TRAIN_MODEL_STAGES)}: pass "all" to run '
            'every stage of the recipe, or "later" to run every stage but the first'
        )
    recipe_stages = _stages(model, bool(refit))
    first = {"epochs": epochs, "batch_size": batch_size, "lr": lr}
    recipe_stages[0] = replace(
        recipe_stages[0], **{k: v for k, v in first.items() if v is not None}
    )
    if dynamics_epochs is not None:
        recipe_stages = [
            replace(s, epochs=dynamics_epochs) if s.name == "dynamics" else s for s in recipe_stages
        ]
    start = 0 if stages == "all" else 1
    history: list[dict[str, float]] = []
    for i, stage in enumerate(recipe_stages[start:], start):
        h = run_stage(
            model,
            stage,
            dataset,
            plugins=plugins,
            seed=seed,
            progress_bar=progress_bar,
            **fit_kwargs,
        )
        history += h if i == 0 else [{f"{stage.name}/{k}": v for k, v in e.items()} for e in h]
    return history
