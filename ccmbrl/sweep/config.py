"""Sweep settings: :class:`SweepConfig`, the per-env :data:`PRESETS`, the ``--quick`` and demo
budgets, and the checks of user input (:func:`make_config`, :func:`parse_betas`).

The presets are also where ``ccmbrl evaluate`` takes an env's scoring settings from (protocol,
planner and its settings, start count, original-space weights), so the CLI scores as the sweep.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "NAMED_PRESETS",
    "OBJECTIVES",
    "PAPER_BETAS",
    "DEFAULT_GRID",
    "QUICK_GRID",
    "PRESETS",
    "PRESET_PROTOCOLS",
    "PROTOCOLS",
    "QUICK",
    "SweepConfig",
    "make_config",
    "parse_betas",
]

#: Sweep protocols: ``finetune`` (the paper's: every β fine-tuned from one β = 0 base model per
#: seed), ``scratch`` (every β trained from initialisation) and ``refit`` (decoupled models such as
#: ``FrameAE``: the base model trained once per seed with its whole recipe, then every β applied
#: only in a refit of its latent dynamics on the frozen encoder's codes).
PROTOCOLS = ("finetune", "scratch", "refit")

#: Planning objectives of the closed-loop scores: ``quadratic`` (the protocol's latent cost
#: ``|z − z_g|²`` to the goal image's latent) or ``return`` (the env's own objective through the
#: model's reward head, ``RewardObjective``; the oracle plans on the true reward).
OBJECTIVES = ("quadratic", "return")


#: Paper's pendulum β list.
PAPER_BETAS = (0.0, 0.0005, 0.005, 0.05, 0.5, 0.7, 0.9, 1.0, 5.0)

#: ``ccmbrl sweep``'s grid where ``--betas`` / ``--seeds`` are not given: the paper's β list on
#: 3 seeds, and with ``--quick`` the smallest paired grid (β = 0 against the paper's β = 0.5 on
#: 2 seeds), so that ``--quick`` stays a run of minutes whatever the preset.
DEFAULT_GRID = {"betas": PAPER_BETAS, "seeds": 3}
QUICK_GRID = {"betas": (0.0, 0.5), "seeds": 2}


@dataclass(frozen=True)
class SweepConfig:
    """Budget and settings of one sweep (see :data:`PRESETS`).

    :param env_id: pixel env id
    :param env_kwargs: ``gym.make`` keyword arguments (pendulum: the paper's ``dt=0.1``)
    :param model: registered world-model name
    :param model_kwargs: model constructor arguments
    :param n_train: training transitions per seed
    :param n_eval_data: held-out transitions (controllability, linear probe)
    :param epochs_base: epochs of the β = 0 base model (``finetune``; ``refit``: of its first
        recipe stage, the autoencoder, whose dynamics stage keeps the recipe's epochs)
    :param epochs_finetune: epochs of each fine-tuned model (``refit``: of each cell's dynamics
        refit)
    :param batch_size: minibatch size
    :param lr: Adam learning rate
    :param loss_kwargs: further ``ControllabilityLoss`` arguments; with ``target`` every β > 0
        is the starting β (``beta_init``) of the automatic β, dual ascent to that level of the
        criterion (``beta="auto"``), and β = 0 the fixed reference
    :param planner: planner name for :func:`ccmbrl.planning.make_planner`
    :param planner_kwargs: planner arguments (horizon comes from the protocol)
    :param eval_protocol: key of :data:`ccmbrl.evaluation.PROTOCOLS`
    :param n_starts: start states per model
    :param eval_steps: steps per episode (default: the protocol's)
    :param state_Q: original-space state weight
    :param state_R: original-space action weight
    :param k_max: longest open-loop prediction
    :param n_pred: trajectories for the prediction error
    :param objective: the planner's objective, one of :data:`OBJECTIVES`
    """

    env_id: str
    env_kwargs: dict = field(default_factory=dict)
    model: str = "E2C"
    model_kwargs: dict = field(default_factory=dict)
    n_train: int = 15_000
    n_eval_data: int = 2_000
    epochs_base: int = 20
    epochs_finetune: int = 10
    batch_size: int = 256
    lr: float = 3e-4
    loss_kwargs: dict = field(default_factory=dict)
    planner: str = "cem"
    planner_kwargs: dict = field(default_factory=dict)
    eval_protocol: str = "pendulum-hanging"
    n_starts: int = 15
    eval_steps: int | None = None
    state_Q: float = 1.0
    state_R: float = 0.01
    k_max: int = 20
    n_pred: int = 32
    objective: str = "quadratic"


def _record_protocol(env_id: str) -> str:
    """The name of the protocol ``env_id``'s record names (what
    :func:`ccmbrl.evaluation.default_protocol` returns), read off the record itself so that the
    sweep settings load without the evaluation package (and torch)."""
    from ccmbrl.envs import get_env_record

    name = get_env_record(env_id).protocol
    if name is None:
        raise ValueError(
            f"{env_id!r}'s env record names no default protocol: register it with "
            "EnvRecord(..., protocol=name), or set the preset's eval_protocol"
        )
    return name


#: The per-env presets replicate the paper: its own E2C, the conv stack chosen by image size
#: (E2C's default is the frame code, which the ``paper`` preset below sweeps).
PAPER_CONV_E2C = {"architecture": "auto"}

#: Full-budget presets. Pendulum: the paper's dt = 0.1 (``env_kwargs``), planning horizon 10
#: (1 s ahead), R = 0.01 (appendix), start hanging as the paper's code. Cart-pole: the PCC
#: protocol (horizon 5, 50 steps; starts within ±π/16, see ``ccmbrl.evaluation``), R = 1
#: (appendix), batch 64, lr 1e-4.
PRESETS: dict[str, SweepConfig] = {
    "ccmbrl/PixelPendulum-v1": SweepConfig(
        "ccmbrl/PixelPendulum-v1",
        env_kwargs={"dt": 0.1},
        model_kwargs=dict(PAPER_CONV_E2C),
        # batch 32 / lr 2e-3 instead of the appendix's 256 / 3e-4: E2C sits on the mean image for
        # ~500 updates before it places the rod, and a 2-core budget cannot pay for 256-batches
        # (measured: bs 32 leaves that plateau at epoch 4 of 5,000 transitions; bs 256 had not)
        batch_size=32,
        lr=2e-3,
        planner_kwargs={"num_samples": 200, "iterations": 4},
    ),
    "ccmbrl/PixelCartPole-v1": SweepConfig(
        "ccmbrl/PixelCartPole-v1",
        model_kwargs=dict(PAPER_CONV_E2C),
        batch_size=64,
        lr=1e-4,
        eval_protocol=_record_protocol("ccmbrl/PixelCartPole-v1"),
        n_starts=10,
        state_R=1.0,
        planner_kwargs={"num_samples": 200, "iterations": 4},
    ),
}


#: Named presets (:func:`make_config`'s ``preset=``), beside the per-env defaults above, with the
#: sweep protocol each is meant for (:data:`PRESET_PROTOCOLS`).
#:
#: ``frameae``: the pixel model that swings the pendulum up (docs/results.md) on the PCC swing-up
#: at the paper's dt = 0.1: ``FrameAE`` with the task's latent layout and its recipe (15
#: autoencoder epochs at batch 128, lr 1e-3, then 60 epochs of latent dynamics), every β applied in
#: a 60-epoch refit of the latent dynamics (``refit``); iCEM at the task's horizon of 20 steps
#: (2 s) on the return objective, 10 starts × 50 steps, as ``benchmarks/bench_control.py``.
#:
#: ``paper``: the paper's regime — E2C's objective, the regulariser acting with the encoder from
#: initialisation (``scratch``) — on the E2C that swings up (the frame code with
#: ``transition_gradient="stop"``, ``posterior_std=0.05``, ``velocity_scale=1.0``), 3,000
#: transitions, the same swing-up protocol and iCEM as ``frameae`` on the latent quadratic cost.
#: The swing-up benchmark both named presets score on (and train at FrameAE's batch and step).
_SWINGUP = SweepConfig(
    "ccmbrl/PixelPendulum-v1",
    env_kwargs={"dt": 0.1},
    batch_size=128,
    lr=1e-3,
    planner="icem",
    planner_kwargs={"horizon": 20},
    eval_protocol=_record_protocol("ccmbrl/PixelPendulum-v1"),
    n_starts=10,
    eval_steps=50,
)

NAMED_PRESETS: dict[str, SweepConfig] = {
    "frameae": dataclasses.replace(
        _SWINGUP, model="FrameAE", epochs_base=15, epochs_finetune=60, objective="return"
    ),
    # the paper's setting on its own model class, made to control (docs/why-control.md §9): E2C's
    # objective with the frame code, every β trained from initialisation (``scratch``: 10 + 5 = 15
    # epochs, FrameAE's autoencoder budget), so the term shapes the encoder through A(z), B(z);
    # planned on the latent quadratic cost (E2C has no reward head). The model arguments are
    # E2C's defaults, written out so that a cached cell keeps its meaning if the defaults move.
    "paper": dataclasses.replace(
        _SWINGUP,
        model="E2C",
        model_kwargs={
            "architecture": "frames",
            "posterior_std": 0.05,
            "transition_gradient": "stop",
            "velocity_scale": 1.0,
        },
        n_train=3_000,
        epochs_base=10,
        epochs_finetune=5,
        objective="quadratic",
    ),
}

#: The sweep protocol each named preset is meant for.
PRESET_PROTOCOLS: dict[str, str] = {"frameae": "refit", "paper": "scratch"}


#: Overrides of ``--quick`` (with :data:`QUICK_GRID`, a sweep of minutes) and of ``ccmbrl demo``.
QUICK = {
    "n_train": 3_000,
    "n_eval_data": 500,
    "epochs_base": 4,
    "epochs_finetune": 2,
    "n_starts": 3,
    "eval_steps": 60,
    "n_pred": 8,
}


def make_config(
    env_id: str | None = None, *, quick: bool = False, preset: str | None = None, **overrides: Any
) -> SweepConfig:
    """The preset of ``env_id`` (or a generic config), with ``--quick`` and explicit overrides.

    :param env_id: pixel env id (may be left out with ``preset``; given, it must be the preset's)
    :param quick: apply :data:`QUICK`
    :param preset: a named preset (:data:`NAMED_PRESETS`, e.g. ``"frameae"``) instead of the
        env's default one
    :param overrides: any :class:`SweepConfig` field (``None`` values are ignored)
    :return: the config
    """
    if preset is not None:
        if preset not in NAMED_PRESETS:
            raise ValueError(f"preset={preset!r} is unknown: choose one of {sorted(NAMED_PRESETS)}")
        cfg = NAMED_PRESETS[preset]
        if env_id is not None and env_id != cfg.env_id:
            raise ValueError(
                f"preset {preset!r} is for {cfg.env_id}, not {env_id}: leave the env out or "
                "pass its own"
            )
    elif env_id is None:
        raise ValueError("make_config needs an env id or a preset name")
    else:
        cfg = PRESETS.get(env_id) or SweepConfig(env_id)
    fields = {f.name for f in dataclasses.fields(SweepConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown sweep settings {bad}: valid ones are {sorted(fields)}")
    changes = dict(QUICK) if quick else {}
    changes.update({k: v for k, v in overrides.items() if v is not None})
    cfg = dataclasses.replace(cfg, **changes)
    if cfg.objective not in OBJECTIVES:
        raise ValueError(f"objective={cfg.objective!r} is unknown: choose one of {OBJECTIVES}")
    return cfg


def parse_betas(text: str | Sequence[float]) -> list[float]:
    """β values from ``"0,0.5,1"`` (or a sequence), checked: finite, ≥ 0, no duplicates.

    :param text: comma-separated numbers or a sequence
    :return: the list, in the given order
    """
    items = text.split(",") if isinstance(text, str) else list(text)
    betas = []
    for item in items:
        try:
            b = float(item)
        except (TypeError, ValueError):
            raise ValueError(
                f"β value {item!r} is not a number: pass a comma-separated list like 0,0.05,0.5"
            ) from None
        from ccmbrl.losses import check_beta  # the one β check (imports torch: here, not above)

        betas.append(check_beta(b))
    if not betas:
        raise ValueError("the β list is empty: pass e.g. --betas 0,0.5")
    if len(set(betas)) != len(betas):
        raise ValueError(f"the β list {betas} has duplicates: list each β once")
    return betas
