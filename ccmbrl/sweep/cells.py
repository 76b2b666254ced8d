"""The work of one sweep cell, run in a worker process: datasets, training, evaluation.

Top-level functions, so that spawned processes and Ray can import them: :func:`run_base` trains
the β = 0 base model of a seed, :func:`run_cell` trains and scores one (β, seed) cell (for the
``refit`` protocol: refits the base model's latent dynamics with the β, :func:`_refit`). Every
closed-loop score, the cells' and the oracle reference's (and ``ccmbrl evaluate``'s), comes from
:func:`control_scores`. The work itself is :mod:`ccmbrl.experiment`'s steps on the cell's spec
(:func:`experiment_spec`): the sweep adds only its cache, its logs and its progress ticks.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ccmbrl.report import write_json
from ccmbrl.sweep.config import SweepConfig
from ccmbrl.sweep.layout import (
    _base_meta,
    _base_settings,
    _cell_path,
    _data_meta,
    _data_path,
    _data_settings,
    _model_path,
    _oracle_settings,
    _read_json,
    _run_dir,
    _tag,
    cell_settings,
    settings_hash,
)

__all__ = [
    "check_refit",
    "control_scores",
    "experiment_spec",
    "oracle_result",
    "run_base",
    "run_cell",
]

#: Where workers report progress (one unit per epoch or evaluation): a callable, set inline by
#: :func:`_map` or in each pool worker by :func:`_init_worker`.
_PROGRESS: Callable[[int], Any] | None = None


def _tick(n: int = 1) -> None:
    if _PROGRESS is not None:
        _PROGRESS(n)


def _init_worker(queue: Any) -> None:
    global _PROGRESS
    _PROGRESS = queue.put


def experiment_spec(
    cfg: SweepConfig, seed: int = 0, beta: float = 0.0, *, epochs: int | None = None
) -> Any:
    """The experiment of one cell of the sweep (:class:`ccmbrl.experiment.ExperimentSpec`).

    :param cfg: the sweep config
    :param seed: the cell's seed (data, initialisation, training, planner, start states)
    :param beta: the cell's β
    :param epochs: epochs of the training run (``None``: the model's recipe)
    :return: the spec
    """
    from ccmbrl import experiment as xp

    planner_kwargs = dict(cfg.planner_kwargs)
    horizon = planner_kwargs.pop("horizon", None)
    planner_seed = planner_kwargs.pop("seed", None)
    if horizon is None:  # the protocol's horizon is the sweep's explicit override
        from ccmbrl.evaluation import get_protocol

        horizon = get_protocol(cfg.eval_protocol).horizon
    loss_kwargs = dict(cfg.loss_kwargs)
    criterion = loss_kwargs.pop("criterion", "log_det")
    # a constraint level makes every β > 0 the start of the automatic β (dual ascent to the
    # target); β = 0 stays the fixed reference each cell is paired with
    auto = "target" in loss_kwargs and beta > 0
    if auto:
        loss_kwargs["beta_init"] = float(beta)
    return xp.ExperimentSpec(
        env=xp.EnvSpec(cfg.env_id, cfg.env_kwargs),
        data=xp.DataSpec(
            n=cfg.n_train, held_out=cfg.n_eval_data, seed=seed, held_out_seed=100_000 + seed
        ),
        model=xp.ModelSpec(
            cfg.model,
            cfg.model_kwargs,
            epochs=epochs,
            batch_size=cfg.batch_size,
            lr=cfg.lr,
            dynamics_epochs=cfg.epochs_finetune,
        ),  # fmt: skip
        # β = 0 also gets the plugin (weight 0): its controllability is logged like every other run
        controllability=xp.ControllabilitySpec("auto" if auto else beta, criterion, loss_kwargs),
        planner=xp.PlannerSpec(cfg.planner, horizon, planner_kwargs, planner_seed),
        protocol=xp.ProtocolSpec(
            cfg.eval_protocol,
            cfg.n_starts,
            cfg.eval_steps,
            getattr(cfg, "objective", "quadratic"),
            state_Q=cfg.state_Q,
            state_R=cfg.state_R,
        ),  # fmt: skip
        seeds=[seed],
    )


def _make_env(cfg: SweepConfig):
    from ccmbrl import experiment as xp

    return xp.make_env(experiment_spec(cfg))


def _dataset(cfg: SweepConfig, out: Path, seed: int, split: str):
    """The seed's training or held-out dataset, collected once and cached under ``OUT/data``.

    The settings file is written before the dataset (which is saved atomically), so a folder
    that exists is complete and was collected with the settings beside it.
    """
    from ccmbrl import experiment as xp
    from ccmbrl.data import TransitionDataset

    path = _data_path(out, seed, split)
    if path.is_dir():
        return TransitionDataset.load(path)
    settings = _data_settings(cfg, seed, split)
    split_name = "train" if split == "train" else "held_out"
    ds = xp.make_dataset(experiment_spec(cfg, seed), split=split_name, seed=seed)
    write_json(
        _data_meta(out, seed, split), {"settings": settings, "hash": settings_hash(settings)}
    )
    ds.save(path)
    return ds


def _logger(out: Path, name: str):
    from stable_baselines3.common.logger import configure

    folder = _run_dir(out, name)
    if folder.exists():  # a cell that is (re)computed starts its run afresh: one curve per run
        shutil.rmtree(folder)
    return configure(str(folder), ["tensorboard"])


def _train(cfg: SweepConfig, out: Path, seed: int, beta: float, epochs: int, init_from, name: str):
    from ccmbrl import experiment as xp

    # the base model keeps the recipe's dynamics epochs; only a refit cell takes epochs_finetune
    spec = experiment_spec(cfg, seed, beta, epochs=epochs).replace(model={"dynamics_epochs": None})
    env = xp.make_env(spec)
    model = xp.build_model(spec, env, seed=seed)
    env.close()
    ds = _dataset(cfg, out, seed, "train")
    logger = _logger(out, name)
    history = xp.train(
        spec,
        model,
        ds,
        seed=seed,
        init_from=init_from,
        logger=logger,
        dump_logs=True,
        callback=lambda *_: _tick(1),
    )
    updates = [h["train/n_updates"] for h in history if "train/n_updates" in h]
    return model, logger, int(updates[-1]) if updates else 0


def _dynamics_stage(model: Any):
    """The model's recipe stage named ``"dynamics"``, or ``None``."""
    return next((s for s in model.recipe_stages() if s.name == "dynamics"), None)


def check_refit(cfg: SweepConfig) -> None:
    """Refuse, before any work, a ``refit`` sweep of a model without a latent-dynamics stage.

    :param cfg: the sweep config
    :raises ValueError: the config's model has no recipe stage named ``"dynamics"``
    """
    from ccmbrl.models import model_class

    env = _make_env(cfg)
    try:
        model = model_class(cfg.model).for_env(env, **cfg.model_kwargs)
    finally:
        env.close()
    if _dynamics_stage(model) is None:
        names = [s.name for s in model.recipe_stages()]
        raise ValueError(
            f"protocol='refit' needs a decoupled model whose recipe has a 'dynamics' stage (e.g. "
            f"FrameAE); {cfg.model}'s recipe has {names}: use protocol 'finetune' or 'scratch'"
        )


def _refit(cfg: SweepConfig, out: Path, seed: int, beta: float, name: str):
    """The seed's base model with its latent dynamics refitted for ``cfg.epochs_finetune`` epochs
    with ``ControllabilityLoss(beta)``, on the frozen encoder's codes (the recipe's ``dynamics``
    stage: its batch size and learning rate; the refit continues the base model's dynamics, so
    β = 0 gets the same extra epochs as every other β).
    """
    import torch

    from ccmbrl import experiment as xp
    from ccmbrl.models import WorldModel

    torch.manual_seed(seed)
    model = WorldModel.load(_model_path(out, seed, "base"))
    ds = _dataset(cfg, out, seed, "train")
    logger = _logger(out, name)
    # the refit's own TensorBoard run and progress ticks (experiment.refit_dynamics passes them)
    history = xp.refit_dynamics(
        experiment_spec(cfg, seed, beta),
        model,
        ds,
        seed=seed,
        logger=logger,
        dump_logs=True,
        callback=lambda *_: _tick(1),
    )
    updates = [h["train/n_updates"] for h in history if "train/n_updates" in h]
    return model, logger, int(updates[-1]) if updates else 0


def run_base(spec: dict) -> str:
    """Train (or reuse) the β = 0 base model of one seed; returns its path.

    :param spec: ``{"config", "out", "seed", "threads"}`` (as built by :func:`run_sweep`)
    :return: path of the saved base model
    """
    import torch

    torch.set_num_threads(int(spec.get("threads", 1)))
    cfg, out, seed = SweepConfig(**spec["config"]), Path(spec["out"]), int(spec["seed"])
    path = _model_path(out, seed, "base")
    if path.exists():
        return str(path)
    settings = _base_settings(cfg, seed)
    meta = {"settings": settings, "hash": settings_hash(settings)}
    write_json(_base_meta(out, seed), meta)  # before the model: see _dataset
    t0 = time.perf_counter()
    model, logger, _ = _train(cfg, out, seed, 0.0, cfg.epochs_base, None, f"base_seed{seed}")
    logger.close()
    saved = str(model.save(path))
    write_json(_base_meta(out, seed), {**meta, "train_s": round(time.perf_counter() - t0, 2)})
    return saved


def run_cell(spec: dict) -> dict:
    """Train and evaluate one (β, seed) cell; writes ``OUT/cells/<β>_seed<s>.json`` and returns it.

    :param spec: ``{"config", "out", "seed", "beta", "protocol", "threads", "plan_threads"}``
    :return: the result row (with its ``settings``, their ``settings_hash``, and its own wall
        times ``train_s`` / ``eval_s``)
    """
    import torch

    from ccmbrl import evaluation as ev

    torch.set_num_threads(int(spec.get("threads", 1)))
    cfg, out = SweepConfig(**spec["config"]), Path(spec["out"])
    seed, beta, protocol = int(spec["seed"]), float(spec["beta"]), spec["protocol"]
    settings = cell_settings(cfg, protocol, beta, seed)
    t0 = time.perf_counter()
    name = f"{_tag(beta)}_seed{seed}"
    if protocol == "finetune":
        base = _model_path(out, seed, "base")
        model, logger, step = _train(cfg, out, seed, beta, cfg.epochs_finetune, str(base), name)
    elif protocol == "refit":
        model, logger, step = _refit(cfg, out, seed, beta, name)
    else:
        epochs = cfg.epochs_base + cfg.epochs_finetune
        model, logger, step = _train(cfg, out, seed, beta, epochs, None, name)
    model.save(_model_path(out, seed, _tag(beta)))
    t1 = time.perf_counter()
    torch.set_num_threads(int(spec.get("plan_threads", 1)))
    model.eval()
    env = _make_env(cfg)
    control = control_scores(cfg, env, model, seed=seed)
    held_out = _dataset(cfg, out, seed, "eval")
    ctrl = ev.model_controllability(model, held_out, seed=seed)
    probe = ev.fit_linear_probe(model, held_out)
    pred = ev.prediction_error(
        model, env, k_max=cfg.k_max, n_trajectories=cfg.n_pred, probe=probe, seed=seed
    )
    env.close()
    per_start = {k: [float(x) for x in v] for k, v in control.items() if k.endswith("_per_start")}
    row = {
        "beta": beta,
        "seed": seed,
        "mpc_cost": control["mpc_cost"],
        "return": control["return"],
        "time_in_goal": control["time_in_goal"],
        **ctrl,
        **pred,
        **per_start,
        "train_s": round(t1 - t0, 2),
        "eval_s": round(time.perf_counter() - t1, 2),
        "settings_hash": settings_hash(settings),
        "settings": settings,
    }
    # one step axis per run: the evaluation is logged at the run's last update count
    for key in ("mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W"):
        logger.record(f"eval/{key}", row[key])
    logger.dump(step)
    logger.close()
    write_json(_cell_path(out, beta, seed), row)
    _tick(1)
    return row


def control_scores(
    cfg: SweepConfig,
    env: Any,
    model: Any = None,
    *,
    seed: int = 0,
    progress_bar: bool = False,
) -> dict[str, Any]:
    """Closed-loop scores under the config's protocol, planner and original-space weights: of
    ``model``, or of the ``StateOracle`` (``ccmbrl.evaluation.oracle_controller``) when ``model``
    is ``None``. The sweep's cells, its oracle reference and ``ccmbrl evaluate`` all score here.

    The planner is ``make_planner(cfg.planner, horizon=protocol.horizon, seed=seed,
    **cfg.planner_kwargs)`` (``planner_kwargs`` may set the horizon), through
    :func:`ccmbrl.experiment.make_controller` and :func:`ccmbrl.experiment.evaluate`. Its
    objective is ``cfg.objective``: the protocol's latent goal cost (``"quadratic"``), or the
    return predicted by the model's reward head (``"return"``: ``RewardObjective(model)``; the
    oracle's true reward).

    :param cfg: the config (``eval_protocol``, ``planner``, ``planner_kwargs``, ``n_starts``,
        ``eval_steps``, ``state_Q``, ``state_R``, ``objective``)
    :param env: the pixel env (``cfg.env_id`` made with ``cfg.env_kwargs``)
    :param model: a world model, or ``None`` for the oracle
    :param seed: seed of the start states and the planner
    :param progress_bar: a bar over start states
    :return: :func:`ccmbrl.evaluation.evaluate_controller`'s dict
    """
    from ccmbrl import experiment as xp

    spec = experiment_spec(cfg, seed)
    if model is None:
        spec = spec.replace(model={"name": xp.ORACLE, "kwargs": {}})
    controller = xp.make_controller(spec, model, env, seed=seed)
    return xp.evaluate(spec, controller, env, seed=seed, progress_bar=progress_bar)


def oracle_result(cfg: SweepConfig, out: str | os.PathLike, seed: int = 0) -> dict:
    """Time-in-goal, MPC cost and return of ``StateOracle`` on the sweep's protocol and planner
    (cached in ``OUT/oracle.json`` with its settings).

    :param cfg: the sweep config
    :param out: the sweep folder
    :param seed: seed of start states and planner
    :return: the evaluation dict (means)
    """
    path = Path(out) / "oracle.json"
    settings = _oracle_settings(cfg, seed)
    cached = _read_json(path) if path.exists() else None
    if cached is not None and cached.get("settings") == settings:
        return {k: v for k, v in cached.items() if k not in ("settings", "settings_hash")}
    env = _make_env(cfg)
    try:
        res = control_scores(cfg, env, None, seed=seed)
    finally:
        env.close()
    res = {k: v for k, v in res.items() if not k.endswith("_per_start")}
    write_json(path, {**res, "settings": settings, "settings_hash": settings_hash(settings)})
    return res


def _strip(cfg: SweepConfig, out: Path, rows: Sequence[dict], strip_beta: float | None):
    """The prediction strip (β = 0 vs ``strip_beta``, first seed), or ``None`` when not possible."""
    from ccmbrl import evaluation as ev
    from ccmbrl.models import WorldModel

    seeds = sorted({r["seed"] for r in rows})
    positive = sorted({r["beta"] for r in rows if r["beta"] > 0})
    if strip_beta is None and positive:
        strip_beta = min(positive, key=lambda b: abs(math.log(b / 0.5)))
    if not seeds or strip_beta is None:
        return None
    files = {
        f"β = {strip_beta:g}": _model_path(out, seeds[0], _tag(strip_beta)),
        "β = 0": _model_path(out, seeds[0], _tag(0.0)),
    }
    if not all(p.exists() for p in files.values()):
        return None
    env = _make_env(cfg)
    try:
        models = {k: WorldModel.load(p).eval() for k, p in files.items()}
        title = f"{cfg.env_id}, seed {seeds[0]}"
        return ev.prediction_strip(env, models, out / "strip.png", title=title)
    except ValueError:  # an env that ends before t9 gets no strip
        return None
    finally:
        env.close()
