"""β sweeps: the paper's experiment (figure 2) as one resumable function, :func:`run_sweep`.

For every seed and every β a world model is trained with ``ControllabilityLoss(beta=β)`` and
measured with :mod:`ccmbrl.evaluation` (MPC cost, return, time-in-goal, ln det W, ln λ_min W,
k-step prediction error). Two protocols:

- ``"finetune"`` (the paper's): per seed one base model at β = 0, then every β (β = 0 included)
  fine-tuned from it, so the β = 0 row is a fine-tuned model of the same budget as the others;
- ``"scratch"``: every β trained from initialisation for ``epochs_base + epochs_finetune``;
- ``"refit"`` (decoupled models, e.g. ``FrameAE``): per seed one base model trained with the
  model's whole recipe at β = 0 (``epochs_base`` epochs of its first stage, the autoencoder), then
  every β (β = 0 included) applied only in an ``epochs_finetune``-epoch refit of the latent
  dynamics on the frozen encoder's codes — the encoder, and so the latent's scale, is the same
  for every β of a seed (preset: ``make_config(preset="frameae")``).

Every cached result carries the settings that shaped it and their hash: each finished (β, seed)
cell (``OUT/cells/*.json``, written atomically as soon as it is done), each dataset
(``OUT/data/*``), base model (``OUT/models/seed*/base.pt``) and the oracle reference. A rerun
reuses what matches, so an interrupted sweep resumes where it stopped, and says how many cells it
reused; a cached result of other settings is refused with a message naming the settings that
differ, or recomputed with ``fresh=True`` (``--fresh``). ``results.csv``, ``summary.md`` and
``beta_sweep.png`` (:mod:`ccmbrl.report`) and the prediction strip are rebuilt from the cells of
the run at the end; every cell keeps its own wall time. Backends: a local process pool (default)
or Ray Tune (``pip install 'ccmbrl[ray]'``).

Split by job: :mod:`~ccmbrl.sweep.config` (settings, presets), :mod:`~ccmbrl.sweep.layout`
(the folder layout, which this package owns, and its settings cache), :mod:`~ccmbrl.sweep.cells`
(the work of one cell) and :mod:`~ccmbrl.sweep.backends` (inline, process pool, Ray).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ccmbrl.report import summarize, write_json, write_report
from ccmbrl.sweep.backends import _map
from ccmbrl.sweep.cells import (
    _dataset,
    _strip,
    check_refit,
    control_scores,
    oracle_result,
    run_base,
    run_cell,
)
from ccmbrl.sweep.config import (
    DEFAULT_GRID,
    NAMED_PRESETS,
    OBJECTIVES,
    PAPER_BETAS,
    PRESET_PROTOCOLS,
    PRESETS,
    PROTOCOLS,
    QUICK,
    QUICK_GRID,
    SweepConfig,
    make_config,
    parse_betas,
)
from ccmbrl.sweep.layout import (
    EVAL_SETTINGS,
    CacheMismatchError,
    _base_meta,
    _cached,
    _mismatch_message,
    _model_path,
    _read_json,
    _remove,
    cell_settings,
    load_cells,
    settings_hash,
)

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
    "CacheMismatchError",
    "SweepConfig",
    "cell_settings",
    "check_refit",
    "control_scores",
    "load_cells",
    "make_config",
    "oracle_result",
    "parse_betas",
    "run_base",
    "run_cell",
    "rescore",
    "run_sweep",
    "settings_hash",
]

#: The settings :func:`rescore` may change: how a model is scored, never how it was trained.
RESCORE_SETTINGS = EVAL_SETTINGS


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
    :param protocol: ``"finetune"`` (the paper's), ``"scratch"`` or ``"refit"`` (decoupled
        models: each β in a refit of the base model's latent dynamics)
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
    if protocol == "refit":
        check_refit(cfg)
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
    shared_base = protocol in ("finetune", "refit")  # one β = 0 base model per seed
    need = sorted({s for _, s in todo}) if shared_base else []
    need = [s for s in need if not _model_path(out, s, "base").exists()]
    cell_epochs = cfg.epochs_finetune if shared_base else (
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
        meta = _read_json(_base_meta(out, s)) if shared_base else None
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


def rescore(
    out: str | os.PathLike,
    *,
    betas: Sequence[float] | None = None,
    seeds: Sequence[int] | None = None,
    progress_bar: bool = True,
    **overrides: Any,
) -> list[dict]:
    """Score a finished sweep's saved models again under other evaluation settings (e.g. another
    planner), without training: every (β, seed) model keeps its pairing with β = 0 of its seed.

    Each result is cached in ``OUT/rescored/<hash>/`` with the evaluation settings and the
    settings hash of the cell whose model it scored; a rerun reuses it, a model retrained since
    (another cell hash) is scored afresh.

    :param out: the sweep folder (its ``config.json``, ``cells/`` and ``models/``)
    :param betas: only these β (default: every finished cell's)
    :param seeds: only these seeds (default: every finished cell's)
    :param progress_bar: a bar over the models
    :param overrides: :data:`RESCORE_SETTINGS` (e.g. ``planner="ilqr",
        planner_kwargs={"horizon": 20}``)
    :return: rows ``{"beta", "seed", "mpc_cost", "return", "time_in_goal", "*_per_start",
        "eval_s", "cell_settings_hash"}``, sorted by β then seed, ready for
        :func:`ccmbrl.report.paired_summary`
    """
    from tqdm.auto import tqdm

    from ccmbrl.models import WorldModel
    from ccmbrl.sweep.cells import _make_env
    from ccmbrl.sweep.layout import _oracle_settings, _tag

    out = Path(out)
    bad = sorted(set(overrides) - set(RESCORE_SETTINGS))
    if bad:
        raise ValueError(
            f"rescore cannot change {bad}: they decide how the models were trained; it changes "
            f"only {list(RESCORE_SETTINGS)} (rerun the sweep for the others)"
        )
    stored = _read_json(out / "config.json")
    if stored is None:
        raise FileNotFoundError(f"{out / 'config.json'} is missing: {out} is not a sweep folder")
    fields = {f.name for f in dataclasses.fields(SweepConfig)}
    cfg = SweepConfig(**{k: v for k, v in stored.items() if k in fields})
    cfg = dataclasses.replace(cfg, **overrides)
    want_b = None if betas is None else {float(b) for b in betas}
    want_s = None if seeds is None else {int(s) for s in seeds}
    cells = [
        r
        for r in load_cells(out)
        if (want_b is None or r["beta"] in want_b) and (want_s is None or r["seed"] in want_s)
    ]
    if not cells:
        raise ValueError(f"no finished cells in {out} for betas={betas}, seeds={seeds}")
    folder = out / "rescored" / settings_hash(_oracle_settings(cfg, 0))
    rows, env = [], None
    try:
        for cell in tqdm(cells, desc=f"rescore {out.name}", disable=not progress_bar):
            beta, seed = float(cell["beta"]), int(cell["seed"])
            settings = {**_oracle_settings(cfg, seed), "cell": cell.get("settings_hash")}
            path = folder / f"{_tag(beta)}_seed{seed}.json"
            cached = _read_json(path) if path.exists() else None
            if cached is not None and cached.get("settings") == settings:
                rows.append({k: v for k, v in cached.items() if k != "settings"})
                continue
            env = env or _make_env(cfg)
            model = WorldModel.load(_model_path(out, seed, _tag(beta))).eval()
            t0 = time.perf_counter()
            res = control_scores(cfg, env, model, seed=seed)
            row = {
                "beta": beta,
                "seed": seed,
                **{k: res[k] for k in ("mpc_cost", "return", "time_in_goal")},
                **{k: [float(x) for x in v] for k, v in res.items() if k.endswith("_per_start")},
                "eval_s": round(time.perf_counter() - t0, 2),
                "cell_settings_hash": cell.get("settings_hash"),
            }
            path.parent.mkdir(parents=True, exist_ok=True)
            write_json(path, {**row, "settings": settings})
            rows.append(row)
    finally:
        if env is not None:
            env.close()
    return sorted(rows, key=lambda r: (r["beta"], r["seed"]))
