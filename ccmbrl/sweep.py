"""β sweeps: the paper's experiment (figure 2) as one resumable function, :func:`run_sweep`.

For every seed and every β a world model is trained with ``ControllabilityLoss(beta=β)`` and
measured with :mod:`ccmbrl.evaluation` (MPC cost, return, time-in-goal, ln det W, ln λ_min W,
k-step prediction error). Two protocols:

- ``"finetune"`` (the paper's): per seed one base model at β = 0, then every β (β = 0 included)
  fine-tuned from it, so the β = 0 row is a fine-tuned model of the same budget as the others;
- ``"scratch"``: every β trained from initialisation for ``epochs_base + epochs_finetune``.

Each finished (β, seed) cell is written to ``OUT/cells/*.json`` at once (atomically), so an
interrupted sweep resumes where it stopped. ``results.csv``, ``summary.md``, ``beta_sweep.png``
and the prediction strip are rebuilt from all finished cells at the end. Backends: a local
process pool (default) or Ray Tune.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# The report half lives in ccmbrl.report; its names stay importable from here.
from ccmbrl.report import (  # noqa: F401
    _make_env,
    _tag,
    mean_ci,
    plot_beta_sweep,
    summarize,
    summary_table,
    write_csv,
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
# Work done in a worker process (top-level functions so that spawn and Ray can import them)
# ---------------------------------------------------------------------------------------------
def _dataset(cfg: SweepConfig, out: Path, seed: int, split: str):
    """The seed's training or held-out dataset, collected once and cached under ``OUT/data``."""
    from ccmbrl.data import TransitionDataset, collect

    path = out / "data" / f"{split}_seed{seed}"
    if path.is_dir():  # saved atomically, so a folder that exists is complete
        return TransitionDataset.load(path)
    n = cfg.n_train if split == "train" else cfg.n_eval_data
    data_seed = seed if split == "train" else 100_000 + seed
    env = _make_env(cfg)
    try:
        ds = collect(env, n, sampler="uniform", seed=data_seed)
    finally:
        env.close()
    ds.save(path)
    return ds


def _logger(out: Path, name: str):
    from stable_baselines3.common.logger import configure

    return configure(str(out / "runs" / name), ["tensorboard"])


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
    fit(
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
    )
    return model, logger


def run_base(spec: dict) -> str:
    """Train (or reuse) the β = 0 base model of one seed; returns its path.

    :param spec: ``{"config", "out", "seed", "threads"}`` (as built by :func:`run_sweep`)
    :return: path of the saved base model
    """
    import torch

    torch.set_num_threads(int(spec.get("threads", 1)))
    cfg, out, seed = SweepConfig(**spec["config"]), Path(spec["out"]), int(spec["seed"])
    path = out / "models" / f"seed{seed}" / "base.pt"
    if path.exists():
        return str(path)
    model, logger = _train(cfg, out, seed, 0.0, cfg.epochs_base, None, f"base_seed{seed}")
    logger.close()
    return str(model.save(path))


def run_cell(spec: dict) -> dict:
    """Train and evaluate one (β, seed) cell; writes ``OUT/cells/<β>_seed<s>.json`` and returns it.

    :param spec: ``{"config", "out", "seed", "beta", "protocol", "threads"}``
    :return: the result row
    """
    import torch

    from ccmbrl import evaluation as ev
    from ccmbrl.planning import make_planner

    torch.set_num_threads(int(spec.get("threads", 1)))
    cfg, out = SweepConfig(**spec["config"]), Path(spec["out"])
    seed, beta = int(spec["seed"]), float(spec["beta"])
    t0 = time.perf_counter()
    if spec["protocol"] == "finetune":
        base = out / "models" / f"seed{seed}" / "base.pt"
        model, logger = _train(
            cfg, out, seed, beta, cfg.epochs_finetune, str(base), f"{_tag(beta)}_seed{seed}"
        )
    else:
        epochs = cfg.epochs_base + cfg.epochs_finetune
        model, logger = _train(cfg, out, seed, beta, epochs, None, f"{_tag(beta)}_seed{seed}")
    model.save(out / "models" / f"seed{seed}" / f"{_tag(beta)}.pt")
    t1 = time.perf_counter()
    model.eval()
    protocol = ev.get_protocol(cfg.eval_protocol)
    env = _make_env(cfg)
    planner = make_planner(cfg.planner, horizon=protocol.horizon, seed=seed, **cfg.planner_kwargs)
    control = ev.evaluate_control(
        model,
        env,
        planner,
        protocol,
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
    row = {
        "beta": beta,
        "seed": seed,
        "mpc_cost": control["mpc_cost"],
        "return": control["return"],
        "time_in_goal": control["time_in_goal"],
        **ctrl,
        **pred,
        "train_s": round(t1 - t0, 2),
        "eval_s": round(time.perf_counter() - t1, 2),
    }
    for key in ("mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W"):
        logger.record(f"eval/{key}", row[key])
    logger.dump(cfg.epochs_finetune)
    logger.close()
    write_json(out / "cells" / f"{_tag(beta)}_seed{seed}.json", row)
    return row


# ---------------------------------------------------------------------------------------------
# Backends
# ---------------------------------------------------------------------------------------------
def _map(fn_name: str, specs: list[dict], backend: str, workers: int, desc: str, progress: bool):
    """Run ``fn_name`` (``"run_base"`` / ``"run_cell"``) on every spec with the chosen backend."""
    if not specs:
        return []
    fn = globals()[fn_name]
    if backend == "ray":
        return _map_ray(fn_name, specs, workers)
    from tqdm.auto import tqdm

    bar = tqdm(total=len(specs), desc=desc, disable=not progress)
    results = []
    if workers <= 1:  # inline: no process start-up, easiest to debug
        for spec in specs:
            results.append(fn(spec))
            bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        # spawn: a forked torch process can deadlock in OpenMP
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(fn, spec) for spec in specs]
            for fut in as_completed(futures):
                results.append(fut.result())
                bar.update()
    bar.close()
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
    :return: rows
    """
    rows = []
    for p in sorted((Path(out) / "cells").glob("*.json")):
        with contextlib.suppress(json.JSONDecodeError):
            rows.append(json.loads(p.read_text()))
    return sorted(rows, key=lambda r: (r["beta"], r["seed"]))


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
    progress_bar: bool = True,
) -> dict[str, Any]:
    """Train and evaluate one model per (β, seed), then write the sweep's report under ``out``.

    :param env_id: pixel env id (presets in :data:`PRESETS`)
    :param betas: β values (β = 0 is added when missing: it is the reference)
    :param seeds: a number of seeds (``0 … N−1``) or explicit seeds
    :param protocol: ``"finetune"`` (the paper's) or ``"scratch"``
    :param out: output folder (results.csv, summary.md, beta_sweep.png, strip.png, runs/, ...)
    :param quick: tiny budget (:data:`QUICK`)
    :param backend: ``"local"`` (process pool) or ``"ray"`` (Ray Tune)
    :param workers: parallel workers (default: the CPU count); torch threads per worker are
        ``cpu_count // workers``
    :param config: a full :class:`SweepConfig` (overrides ``env_id``'s preset and ``quick``)
    :param strip_beta: the β > 0 column of the prediction strip (default: the one nearest 0.5)
    :param oracle: also measure the ``StateOracle`` with the same planner and protocol
    :param progress_bar: show progress bars
    :return: ``{"rows", "summary", "paths", "config", "oracle"}``
    """
    betas = parse_betas(betas) if isinstance(betas, str) else parse_betas(list(betas))
    if 0.0 not in betas:
        betas = [0.0, *betas]
    seed_list = list(range(int(seeds))) if isinstance(seeds, (int, np.integer)) else list(seeds)
    if not seed_list or any(int(s) < 0 for s in seed_list):
        raise ValueError(f"seeds={seeds!r}: pass a positive count or a list of seeds ≥ 0")
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is unknown: choose one of {PROTOCOLS}")
    if backend not in ("local", "ray"):
        raise ValueError(f"backend={backend!r} is unknown: choose 'local' or 'ray'")
    cpus = os.cpu_count() or 1
    workers = int(workers or cpus)
    if workers < 1:
        raise ValueError(f"workers={workers} must be at least 1")
    cfg = config or make_config(env_id, quick=quick)
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "config.json", {"protocol": protocol, **dataclasses.asdict(cfg)})
    common = {"config": dataclasses.asdict(cfg), "out": str(out)}
    common["threads"] = max(1, cpus // workers)
    t0 = time.perf_counter()

    # datasets first, in this process: every worker then only loads them
    for s in seed_list:
        _dataset(cfg, out, s, "train")
        _dataset(cfg, out, s, "eval")
    done = {(r["beta"], r["seed"]) for r in load_cells(out)}
    todo = [(b, s) for s in seed_list for b in betas if (b, s) not in done]
    if protocol == "finetune":
        need = sorted({s for _, s in todo})
        # fewer tasks than workers (one seed): give each task the idle cores' threads
        threads = max(1, cpus // max(1, min(workers, len(need))))
        specs = [{**common, "seed": s, "threads": threads} for s in need]
        _map("run_base", specs, backend, workers, "base models", progress_bar)
    threads = max(1, cpus // max(1, min(workers, len(todo))))
    specs = [
        {**common, "seed": s, "beta": b, "protocol": protocol, "threads": threads} for b, s in todo
    ]
    _map("run_cell", specs, backend, workers, f"sweep {env_id}", progress_bar)

    oracle_res = oracle_result(cfg, out, seed_list[0]) if oracle else None
    rows = [r for r in load_cells(out) if r["beta"] in betas and r["seed"] in seed_list]
    paths = write_report(
        rows,
        out,
        cfg=cfg,
        protocol=protocol,
        strip_beta=strip_beta,
        oracle=oracle_res,
        wall_s=time.perf_counter() - t0,
    )
    return {
        "rows": rows,
        "summary": summarize(rows),
        "paths": paths,
        "config": cfg,
        "oracle": oracle_res,
    }


# ---------------------------------------------------------------------------------------------
# The oracle reference (the report itself is in ccmbrl.report)
# ---------------------------------------------------------------------------------------------
def oracle_result(cfg: SweepConfig, out: Path, seed: int = 0) -> dict:
    """Time-in-goal, MPC cost and return of ``StateOracle`` on the sweep's protocol and planner
    (cached in ``OUT/oracle.json``).

    :param cfg: the sweep config
    :param out: the sweep folder
    :param seed: seed of start states and planner
    :return: the evaluation dict (means)
    """
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import StateOracle, make_planner

    path = out / "oracle.json"
    if path.exists():
        return json.loads(path.read_text())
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
    write_json(path, res)
    return res
