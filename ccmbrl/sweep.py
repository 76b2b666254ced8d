"""β sweeps: the paper's experiment (figure 2) as one resumable function, :func:`run_sweep`.

For every seed and every β a world model is trained with ``ControllabilityLoss(beta=β)`` and
measured with :mod:`ccmbrl.evaluation` (MPC cost, return, time-in-goal, ln det W, ln λ_min W,
k-step prediction error). Two protocols:

- ``"finetune"`` (the paper's): per seed one base model at β = 0, then every β (β = 0 included)
  fine-tuned from it, so the β = 0 row is a fine-tuned model of the same budget as the others;
- ``"scratch"``: every β trained from initialisation for ``epochs_base + epochs_finetune``.

Every cached result carries the settings that shaped it and their hash: each finished (β, seed)
cell (``OUT/cells/*.json``, written atomically as soon as it is done), each dataset
(``OUT/data/*``), base model (``OUT/models/seed*/base.pt``) and the oracle reference. A rerun
reuses what matches, so an interrupted sweep resumes where it stopped, and says how many cells it
reused; a cached result of other settings is refused with a message naming the settings that
differ, or recomputed with ``fresh=True`` (``--fresh``). ``results.csv``, ``summary.md`` and
``beta_sweep.png`` (:mod:`ccmbrl.report`) and the prediction strip are rebuilt from the cells of
the run at the end; every cell keeps its own wall time. Backends: a local process pool (default)
or Ray Tune (``pip install 'ccmbrl[ray]'``).

Folder layout (owned by this module)::

    OUT/config.json            the run's settings and their hash
    OUT/cells/beta<β>_seed<s>.json   one result row, with its settings and wall times
    OUT/data/{train,eval}_seed<s>/   datasets (+ .settings.json beside them)
    OUT/models/seed<s>/base.pt, beta<β>.pt   models (+ base.json: the base model's settings)
    OUT/runs/<name>/           TensorBoard runs (SB3 logger; train/* and eval/* on one step axis)
    OUT/oracle.json            the StateOracle reference, with its settings
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ccmbrl.report import (
    summarize,
    summary_table,  # noqa: F401  (re-exported: examples print it)
    write_json,
    write_report,
)

#: Sweep protocols.
PROTOCOLS = ("finetune", "scratch")
#: Paper's pendulum β list.
PAPER_BETAS = (0.0, 0.0005, 0.005, 0.05, 0.5, 0.7, 0.9, 1.0, 5.0)


@dataclass(frozen=True)
class SweepConfig:
    """Budget and settings of one sweep (see :data:`PRESETS`).

    :param env_id: pixel env id
    :param env_kwargs: ``gym.make`` keyword arguments (pendulum: the paper's ``dt=0.1``)
    :param model: registered world-model name
    :param model_kwargs: model constructor arguments
    :param n_train: training transitions per seed
    :param n_eval_data: held-out transitions (controllability, linear probe)
    :param epochs_base: epochs of the β = 0 base model (``finetune``)
    :param epochs_finetune: epochs of each fine-tuned model
    :param batch_size: minibatch size
    :param lr: Adam learning rate
    :param loss_kwargs: further ``ControllabilityLoss`` arguments
    :param planner: planner name for :func:`ccmbrl.planning.make_planner`
    :param planner_kwargs: planner arguments (horizon comes from the protocol)
    :param eval_protocol: key of :data:`ccmbrl.evaluation.PROTOCOLS`
    :param n_starts: start states per model
    :param eval_steps: steps per episode (default: the protocol's)
    :param state_Q: original-space state weight
    :param state_R: original-space action weight
    :param k_max: longest open-loop prediction
    :param n_pred: trajectories for the prediction error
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


#: Full-budget presets. Pendulum: the paper's dt = 0.1 (``env_kwargs``), planning horizon 10
#: (1 s ahead), R = 0.01 (appendix), start hanging as the paper's code. Cart-pole: the PCC
#: protocol (horizon 5, 50 steps; starts within ±π/16, see ``ccmbrl.evaluation``), R = 1
#: (appendix), batch 64, lr 1e-4.
PRESETS: dict[str, SweepConfig] = {
    "ccmbrl/PixelPendulum-v1": SweepConfig(
        "ccmbrl/PixelPendulum-v1",
        env_kwargs={"dt": 0.1},
        # batch 32 / lr 2e-3 instead of the appendix's 256 / 3e-4: E2C sits on the mean image for
        # ~500 updates before it places the rod, and a 2-core budget cannot pay for 256-batches
        # (measured: bs 32 leaves that plateau at epoch 4 of 5,000 transitions; bs 256 had not)
        batch_size=32,
        lr=2e-3,
        planner_kwargs={"num_samples": 200, "iterations": 4},
    ),
    "ccmbrl/PixelCartPole-v1": SweepConfig(
        "ccmbrl/PixelCartPole-v1",
        batch_size=64,
        lr=1e-4,
        eval_protocol="cartpole",
        n_starts=10,
        state_R=1.0,
        planner_kwargs={"num_samples": 200, "iterations": 4},
    ),
}

#: Overrides of ``--quick`` (a 2-β, 1-seed sweep in a few minutes) and of ``ccmbrl demo``.
QUICK = {
    "n_train": 3_000,
    "n_eval_data": 500,
    "epochs_base": 4,
    "epochs_finetune": 2,
    "n_starts": 3,
    "eval_steps": 60,
    "n_pred": 8,
}
DEMO = {
    "n_train": 5_000,
    "n_eval_data": 1_000,
    "epochs_base": 8,
    "epochs_finetune": 3,
    "n_starts": 5,
    "eval_steps": 80,
    "n_pred": 16,
}


def make_config(env_id: str, *, quick: bool = False, **overrides: Any) -> SweepConfig:
    """The preset of ``env_id`` (or a generic config), with ``--quick`` and explicit overrides.

    :param env_id: pixel env id
    :param quick: apply :data:`QUICK`
    :param overrides: any :class:`SweepConfig` field (``None`` values are ignored)
    :return: the config
    """
    cfg = PRESETS.get(env_id) or SweepConfig(env_id)
    fields = {f.name for f in dataclasses.fields(SweepConfig)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown sweep settings {bad}: valid ones are {sorted(fields)}")
    changes = dict(QUICK) if quick else {}
    changes.update({k: v for k, v in overrides.items() if v is not None})
    return dataclasses.replace(cfg, **changes)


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
        if not math.isfinite(b) or b < 0:
            raise ValueError(
                f"β value {item!r} must be a finite number ≥ 0 (β = 0 is the baseline)"
            )
        betas.append(b)
    if not betas:
        raise ValueError("the β list is empty: pass e.g. --betas 0,0.5")
    if len(set(betas)) != len(betas):
        raise ValueError(f"the β list {betas} has duplicates: list each β once")
    return betas


# ---------------------------------------------------------------------------------------------
# Settings of every cached result, and their hashes
# ---------------------------------------------------------------------------------------------
class CacheMismatchError(ValueError):
    """A sweep folder holds results computed with other settings than the ones asked for."""


def _tag(beta: float) -> str:
    return f"beta{beta:g}"


def _version() -> str:
    from ccmbrl import __version__

    return __version__


def _jsonable(settings: dict[str, Any]) -> dict[str, Any]:
    """The settings as they read back from JSON (tuples become lists), so stored ones compare."""
    return json.loads(json.dumps(settings, default=str))


def settings_hash(settings: dict[str, Any]) -> str:
    """A short, stable hash of JSON-able settings (key order does not matter).

    :param settings: the settings
    :return: 16 hex digits of their SHA-256
    """
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cell_settings(cfg: SweepConfig, protocol: str, beta: float, seed: int) -> dict[str, Any]:
    """Every setting that shapes the result of one (β, seed) cell: the whole config, the protocol,
    β, the seed and the ccmbrl version.

    :param cfg: the sweep config
    :param protocol: ``"finetune"`` or ``"scratch"``
    :param beta: the cell's β
    :param seed: the cell's seed
    :return: JSON-able settings
    """
    return _jsonable(
        {
            "ccmbrl": _version(),
            "protocol": protocol,
            **dataclasses.asdict(cfg),
            "beta": float(beta),
            "seed": int(seed),
        }
    )


def _data_settings(cfg: SweepConfig, seed: int, split: str) -> dict[str, Any]:
    size = "n_train" if split == "train" else "n_eval_data"  # named as in SweepConfig
    return _jsonable(
        {
            "ccmbrl": _version(),
            "env_id": cfg.env_id,
            "env_kwargs": cfg.env_kwargs,
            size: int(getattr(cfg, size)),
            "sampler": "uniform",
            "split": split,
            "seed": int(seed),
        }
    )


def _base_settings(cfg: SweepConfig, seed: int) -> dict[str, Any]:
    keys = ("env_id", "env_kwargs", "model", "model_kwargs", "n_train", "epochs_base",
            "batch_size", "lr", "loss_kwargs")  # fmt: skip
    return _jsonable(
        {"ccmbrl": _version(), **{k: getattr(cfg, k) for k in keys}, "seed": int(seed)}
    )


def _oracle_settings(cfg: SweepConfig, seed: int) -> dict[str, Any]:
    keys = ("env_id", "env_kwargs", "planner", "planner_kwargs", "eval_protocol", "n_starts",
            "eval_steps", "state_Q", "state_R")  # fmt: skip
    return _jsonable(
        {"ccmbrl": _version(), **{k: getattr(cfg, k) for k in keys}, "seed": int(seed)}
    )


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


# Paths of the folder layout (see the module docstring)
def _cell_path(out: Path, beta: float, seed: int) -> Path:
    return out / "cells" / f"{_tag(beta)}_seed{seed}.json"


def _data_path(out: Path, seed: int, split: str) -> Path:
    return out / "data" / f"{split}_seed{seed}"


def _data_meta(out: Path, seed: int, split: str) -> Path:
    return out / "data" / f"{split}_seed{seed}.settings.json"


def _model_path(out: Path, seed: int, name: str) -> Path:
    return out / "models" / f"seed{seed}" / f"{name}.pt"


def _base_meta(out: Path, seed: int) -> Path:
    return out / "models" / f"seed{seed}" / "base.json"


def _run_dir(out: Path, name: str) -> Path:
    return out / "runs" / name


@dataclass
class _Cached:
    """One cached artifact: what it is, where it lies, what it was computed with."""

    kind: str  # "cell", "dataset", "base model", "oracle"
    name: str
    paths: list[Path]
    stored: dict | None  # the settings it records (None: none recorded)
    wanted: dict


def _differences(stored: dict | None, wanted: dict) -> list[str]:
    if stored is None:
        return ["no recorded settings (written by an older ccmbrl)"]
    keys = sorted(set(stored) | set(wanted))
    return [
        f"{k}: {json.dumps(stored.get(k))} → {json.dumps(wanted.get(k))}"
        for k in keys
        if stored.get(k) != wanted.get(k)
    ]


def _remove(paths: Sequence[Path]) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


# ---------------------------------------------------------------------------------------------
# Work done in a worker process (top-level functions so that spawn and Ray can import them)
# ---------------------------------------------------------------------------------------------
#: Where workers report progress (one unit per epoch or evaluation): a callable, set inline by
#: :func:`_map` or in each pool worker by :func:`_init_worker`.
_PROGRESS: Callable[[int], Any] | None = None


def _tick(n: int = 1) -> None:
    if _PROGRESS is not None:
        _PROGRESS(n)


def _init_worker(queue: Any) -> None:
    global _PROGRESS
    _PROGRESS = queue.put


def _make_env(cfg: SweepConfig):
    import gymnasium as gym

    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids in a fresh worker)

    return gym.make(cfg.env_id, **cfg.env_kwargs)


def _dataset(cfg: SweepConfig, out: Path, seed: int, split: str):
    """The seed's training or held-out dataset, collected once and cached under ``OUT/data``.

    The settings file is written before the dataset (which is saved atomically), so a folder
    that exists is complete and was collected with the settings beside it.
    """
    from ccmbrl.data import TransitionDataset, collect

    path = _data_path(out, seed, split)
    if path.is_dir():
        return TransitionDataset.load(path)
    settings = _data_settings(cfg, seed, split)
    env = _make_env(cfg)
    try:
        data_seed = seed if split == "train" else 100_000 + seed
        n = cfg.n_train if split == "train" else cfg.n_eval_data
        ds = collect(env, n, sampler="uniform", seed=data_seed)
    finally:
        env.close()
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
    import torch

    from ccmbrl.losses import ControllabilityLoss
    from ccmbrl.models import model_class
    from ccmbrl.training import fit

    torch.manual_seed(seed)
    env = _make_env(cfg)
    model = model_class(cfg.model).for_env(env, **cfg.model_kwargs)
    env.close()
    ds = _dataset(cfg, out, seed, "train")
    # β = 0 also gets the plugin (weight 0): its controllability is logged like every other run
    plugins = [ControllabilityLoss(beta=beta, **cfg.loss_kwargs)]
    logger = _logger(out, name)
    history = fit(
        model,
        ds,
        plugins=plugins,
        epochs=epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=seed,
        init_from=init_from,
        logger=logger,
        dump_logs=True,
        callback=lambda *_: _tick(1),
    )
    n_updates = int(history[-1].get("train/n_updates", 0)) if history else 0
    return model, logger, n_updates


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
    from ccmbrl.planning import make_planner

    torch.set_num_threads(int(spec.get("threads", 1)))
    cfg, out = SweepConfig(**spec["config"]), Path(spec["out"])
    seed, beta, protocol = int(spec["seed"]), float(spec["beta"]), spec["protocol"]
    settings = cell_settings(cfg, protocol, beta, seed)
    t0 = time.perf_counter()
    name = f"{_tag(beta)}_seed{seed}"
    if protocol == "finetune":
        base = _model_path(out, seed, "base")
        model, logger, step = _train(cfg, out, seed, beta, cfg.epochs_finetune, str(base), name)
    else:
        epochs = cfg.epochs_base + cfg.epochs_finetune
        model, logger, step = _train(cfg, out, seed, beta, epochs, None, name)
    model.save(_model_path(out, seed, _tag(beta)))
    t1 = time.perf_counter()
    torch.set_num_threads(int(spec.get("plan_threads", 1)))
    model.eval()
    eval_protocol = ev.get_protocol(cfg.eval_protocol)
    env = _make_env(cfg)
    planner = make_planner(
        cfg.planner, horizon=eval_protocol.horizon, seed=seed, **cfg.planner_kwargs
    )
    control = ev.evaluate_control(
        model,
        env,
        planner,
        eval_protocol,
        n_starts=cfg.n_starts,
        steps=cfg.eval_steps,
        state_Q=cfg.state_Q,
        state_R=cfg.state_R,
        seed=seed,
    )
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


# ---------------------------------------------------------------------------------------------
# Backends
# ---------------------------------------------------------------------------------------------
def _map(fn_name: str, specs: list[dict], backend: str, workers: int, bar: Any) -> list:
    """Run ``fn_name`` (``"run_base"`` / ``"run_cell"``) on every spec with the chosen backend.

    Workers report one unit of progress per epoch and per evaluation to ``bar`` (a tqdm bar);
    the Ray backend reports whole tasks.
    """
    global _PROGRESS
    if not specs:
        return []
    fn = globals()[fn_name]
    if backend == "ray":
        results = _map_ray(fn_name, specs, workers)
        bar.update(sum(int(s["units"]) for s in specs))
        return results
    if min(workers, len(specs)) <= 1:  # inline: no process start-up, easiest to debug
        import torch

        threads, saved = torch.get_num_threads(), _PROGRESS
        _PROGRESS = bar.update
        try:
            return [fn(spec) for spec in specs]
        finally:
            _PROGRESS = saved
            torch.set_num_threads(threads)
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # spawn: a forked torch process can deadlock in OpenMP
    progress = ctx.Queue()
    with ProcessPoolExecutor(
        min(workers, len(specs)), mp_context=ctx, initializer=_init_worker, initargs=(progress,)
    ) as pool:
        futures = [pool.submit(fn, spec) for spec in specs]
        pending = set(futures)
        while pending:
            _, pending = wait(pending, timeout=0.2)
            while True:
                try:
                    bar.update(progress.get_nowait())
                except queue_mod.Empty:
                    break
        results = [f.result() for f in futures]
    return results


def _ray_trainable(config: dict, specs: list[dict], fn_name: str) -> None:
    from ray import tune

    result = globals()[fn_name](specs[config["index"]])
    tune.report({"result": json.dumps(result)})


def _map_ray(fn_name: str, specs: list[dict], workers: int) -> list:
    try:
        import ray
        from ray import tune
    except ImportError:
        raise ValueError(
            "backend='ray' needs Ray Tune: pip install 'ccmbrl[ray]' (or use --backend local)"
        ) from None
    if not ray.is_initialized():
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    out = Path(specs[0]["out"]).resolve()
    trainable = tune.with_resources(
        tune.with_parameters(_ray_trainable, specs=specs, fn_name=fn_name), {"cpu": 1}
    )
    tuner = tune.Tuner(
        trainable,
        param_space={"index": tune.grid_search(list(range(len(specs))))},
        tune_config=tune.TuneConfig(max_concurrent_trials=workers),
        run_config=tune.RunConfig(
            name=f"{fn_name}_{int(time.time())}", storage_path=str(out / "ray"), verbose=0
        ),
    )
    grid = tuner.fit()
    results = []
    for res in grid:
        if res.error is not None:
            raise RuntimeError(f"a Ray trial failed: {res.error}")
        results.append(json.loads(res.metrics["result"]))
    return results


# ---------------------------------------------------------------------------------------------
# The sweep
# ---------------------------------------------------------------------------------------------
def load_cells(out: str | os.PathLike) -> list[dict]:
    """All finished (β, seed) rows of a sweep folder, sorted by β then seed.

    :param out: the sweep's output folder
    :return: rows (each with the ``settings`` it was computed with, where recorded)
    """
    rows = []
    for p in sorted((Path(out) / "cells").glob("*.json")):
        row = _read_json(p)
        if row is not None:
            rows.append(row)
    return sorted(rows, key=lambda r: (r["beta"], r["seed"]))


def _cached(cfg: SweepConfig, out: Path, protocol: str, cells, seeds, oracle: bool) -> list:
    """Every artifact of ``out`` this run would reuse, with the settings it records."""
    found: list[_Cached] = []
    for s in seeds:
        for split in ("train", "eval"):
            path, meta = _data_path(out, s, split), _data_meta(out, s, split)
            if path.exists():
                stored = (_read_json(meta) or {}).get("settings")
                wanted = _data_settings(cfg, s, split)
                found.append(_Cached("dataset", f"{split}_seed{s}", [path, meta], stored, wanted))
        base = _model_path(out, s, "base")
        if protocol == "finetune" and base.exists():
            stored = (_read_json(_base_meta(out, s)) or {}).get("settings")
            found.append(_Cached("base model", f"seed{s}", [base, _base_meta(out, s),
                                 _run_dir(out, f"base_seed{s}")], stored,
                                 _base_settings(cfg, s)))  # fmt: skip
    for b, s in cells:
        path = _cell_path(out, b, s)
        row = _read_json(path) if path.exists() else None
        if row is not None:
            paths = [path, _model_path(out, s, _tag(b)), _run_dir(out, f"{_tag(b)}_seed{s}")]
            wanted = cell_settings(cfg, protocol, b, s)
            found.append(_Cached("cell", path.stem, paths, row.get("settings"), wanted))
    if oracle and (out / "oracle.json").exists():
        stored = (_read_json(out / "oracle.json") or {}).get("settings")
        wanted = _oracle_settings(cfg, seeds[0])
        found.append(_Cached("oracle", "oracle", [out / "oracle.json"], stored, wanted))
    return found


def _mismatch_message(out: Path, stale: list[_Cached]) -> str:
    diffs: dict[str, None] = {}
    for c in stale:
        for d in _differences(c.stored, c.wanted):
            diffs.setdefault(d)
    kinds: dict[str, list[str]] = {}
    for c in stale:
        kinds.setdefault(c.kind, []).append(c.name)
    where = "; ".join(f"{k}: {', '.join(v)}" for k, v in kinds.items())
    return (
        f"{out} holds results computed with other settings ({where}); differing settings: "
        f"{'; '.join(diffs)}. Rerun with --fresh (fresh=True) to recompute them, or choose "
        "another --out folder"
    )


def run_sweep(
    env_id: str,
    betas: Sequence[float] | str = (0.0, 0.5),
    seeds: int | Sequence[int] = 1,
    *,
    protocol: str = "finetune",
    out: str | os.PathLike = "sweep_out",
    quick: bool = False,
    backend: str = "local",
    workers: int | None = None,
    config: SweepConfig | None = None,
    strip_beta: float | None = None,
    oracle: bool = True,
    fresh: bool = False,
    threads: int | str = "auto",
    progress_bar: bool = True,
    verbose: int = 1,
) -> dict[str, Any]:
    """Train and evaluate one model per (β, seed), then write the sweep's report under ``out``.

    Finished cells of the same settings are reused; cached results of other settings are
    refused (:class:`CacheMismatchError`, naming the differing settings) unless ``fresh``.

    :param env_id: pixel env id (presets in :data:`PRESETS`)
    :param betas: β values (β = 0 is added when missing: it is the reference)
    :param seeds: a number of seeds (``0 … N−1``) or explicit seeds
    :param protocol: ``"finetune"`` (the paper's) or ``"scratch"``
    :param out: output folder (results.csv, summary.md, beta_sweep.png, strip.png, runs/, ...)
    :param quick: tiny budget (:data:`QUICK`)
    :param backend: ``"local"`` (process pool) or ``"ray"`` (Ray Tune)
    :param workers: parallel worker processes (default: the CPU count)
    :param config: a full :class:`SweepConfig` (overrides ``env_id``'s preset and ``quick``)
    :param strip_beta: the β > 0 column of the prediction strip (default: the one nearest 0.5)
    :param oracle: also measure the ``StateOracle`` with the same planner and protocol
    :param fresh: recompute cached results whose settings differ (instead of refusing them);
        results of the same settings are still reused
    :param threads: torch threads per worker: ``"auto"`` (training: the idle cores shared among
        the workers running at once; evaluation: 1, see :mod:`ccmbrl.threads`) or a number
    :param progress_bar: show a progress bar (one step per epoch and per evaluation)
    :param verbose: 1: print what is reused and computed; 0: nothing
    :return: ``{"rows", "summary", "paths", "config", "oracle", "reused", "cells", "wall_s"}``
    """
    from tqdm.auto import tqdm

    from ccmbrl.threads import idle_cores, resolve_threads

    t0 = time.perf_counter()
    betas = parse_betas(betas) if isinstance(betas, str) else parse_betas(list(betas))
    if 0.0 not in betas:
        betas = [0.0, *betas]
    seed_list = list(range(int(seeds))) if isinstance(seeds, (int, np.integer)) else list(seeds)
    if not seed_list or any(int(s) < 0 for s in seed_list):
        raise ValueError(f"seeds={seeds!r}: pass a positive count or a list of seeds ≥ 0")
    seed_list = [int(s) for s in seed_list]
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is unknown: choose one of {PROTOCOLS}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend={backend!r} is unknown: choose 'local' or 'ray'")
    workers = int(workers or os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers={workers} must be at least 1")
    resolve_threads(threads)  # checks the value before any work
    idle = idle_cores()  # before this run loads the cores itself
    cfg = config or make_config(env_id, quick=quick)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)

    cells = [(b, s) for s in seed_list for b in betas]
    cached = _cached(cfg, out, protocol, cells, seed_list, oracle)
    stale = [c for c in cached if c.stored != c.wanted]
    if stale and not fresh:
        raise CacheMismatchError(_mismatch_message(out, stale))
    for c in stale:
        _remove(c.paths)
    done = {(c.wanted["beta"], c.wanted["seed"]) for c in cached if c.kind == "cell"} - {
        (c.wanted["beta"], c.wanted["seed"]) for c in stale if c.kind == "cell"
    }
    todo = [(b, s) for b, s in cells if (b, s) not in done]
    reused = len(cells) - len(todo)
    if verbose:
        redo = f" ({len(stale)} cached results of other settings removed: --fresh)" if stale else ""
        print(f"{reused} of {len(cells)} cells reused, {len(todo)} to compute{redo}", flush=True)
    run_settings = {"protocol": protocol, **dataclasses.asdict(cfg)}
    write_json(out / "config.json", {**run_settings, "settings_hash": settings_hash(run_settings)})
    common = {"config": dataclasses.asdict(cfg), "out": str(out)}

    def fit_threads(tasks: int) -> int:
        if isinstance(threads, str) and threads.strip().lower() == "auto":
            return max(1, idle // max(1, min(workers, tasks)))
        return resolve_threads(threads)

    plan_threads = resolve_threads(threads, work="plan")

    # datasets first, in this process: every worker then only loads them
    for s in seed_list:
        _dataset(cfg, out, s, "train")
        _dataset(cfg, out, s, "eval")
    need = sorted({s for _, s in todo}) if protocol == "finetune" else []
    need = [s for s in need if not _model_path(out, s, "base").exists()]
    cell_epochs = cfg.epochs_finetune if protocol == "finetune" else (
        cfg.epochs_base + cfg.epochs_finetune
    )  # fmt: skip
    total = len(need) * cfg.epochs_base + len(todo) * (cell_epochs + 1)
    bar = tqdm(total=total, desc=f"sweep {env_id}", unit="step", disable=not progress_bar)
    try:
        specs = [{**common, "seed": s, "threads": fit_threads(len(need)),
                  "units": cfg.epochs_base} for s in need]  # fmt: skip
        bar.set_postfix_str(f"{len(need)} base model(s): epochs")
        _map("run_base", specs, backend, workers, bar)
        specs = [
            {**common, "seed": s, "beta": b, "protocol": protocol, "units": cell_epochs + 1,
             "threads": fit_threads(len(todo)), "plan_threads": plan_threads}
            for b, s in todo
        ]  # fmt: skip
        bar.set_postfix_str(f"{len(todo)} cell(s): epochs + evaluation")
        _map("run_cell", specs, backend, workers, bar)
    finally:
        bar.close()

    oracle_res = oracle_result(cfg, out, seed_list[0]) if oracle else None
    rows = [r for r in load_cells(out) if (r["beta"], r["seed"]) in set(cells)]
    for r in rows:
        r.pop("settings", None)
    figures = {}
    strip = _strip(cfg, out, rows, strip_beta)
    if strip is not None:
        figures["prediction strip"] = strip
    base_s = {}
    for s in seed_list:
        meta = _read_json(_base_meta(out, s)) if protocol == "finetune" else None
        if meta and "train_s" in meta:
            base_s[s] = meta["train_s"]
    wall = time.perf_counter() - t0
    run = {"cells": len(cells), "reused": reused, "wall_s": wall, "base_s": base_s}
    paths = write_report(
        rows,
        out,
        title=f"{cfg.env_id} ({protocol})",
        settings=run_settings,
        oracle=oracle_res,
        run=run,
        figures=figures,
    )
    if strip is not None:
        paths["strip"] = strip
    return {
        "rows": rows,
        "summary": summarize(rows),
        "paths": paths,
        "config": cfg,
        "oracle": oracle_res,
        "reused": reused,
        "cells": len(cells),
        "wall_s": wall,
    }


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


# ---------------------------------------------------------------------------------------------
# The oracle reference
# ---------------------------------------------------------------------------------------------
def oracle_result(cfg: SweepConfig, out: str | os.PathLike, seed: int = 0) -> dict:
    """Time-in-goal, MPC cost and return of ``StateOracle`` on the sweep's protocol and planner
    (cached in ``OUT/oracle.json`` with its settings).

    :param cfg: the sweep config
    :param out: the sweep folder
    :param seed: seed of start states and planner
    :return: the evaluation dict (means)
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import StateOracle, make_planner

    path = Path(out) / "oracle.json"
    settings = _oracle_settings(cfg, seed)
    cached = _read_json(path) if path.exists() else None
    if cached is not None and cached.get("settings") == settings:
        return {k: v for k, v in cached.items() if k not in ("settings", "settings_hash")}
    protocol = ev.get_protocol(cfg.eval_protocol)
    env = _make_env(cfg)
    oracle = StateOracle(env=env)
    planner = make_planner(cfg.planner, horizon=protocol.horizon, seed=seed, **cfg.planner_kwargs)
    cost = ev.oracle_cost(oracle, env, protocol)
    res = ev.evaluate_control(oracle, env, planner, protocol, latent_fn=ev.oracle_latent_fn(oracle),
                              cost=cost, n_starts=cfg.n_starts, steps=cfg.eval_steps,
                              state_Q=cfg.state_Q, state_R=cfg.state_R, seed=seed)  # fmt: skip
    env.close()
    res = {k: v for k, v in res.items() if not k.endswith("_per_start")}
    write_json(path, {**res, "settings": settings, "settings_hash": settings_hash(settings)})
    return res
