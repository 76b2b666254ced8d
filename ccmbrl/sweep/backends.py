"""Where the sweep's cells run: inline, a local process pool (spawn), or Ray Tune.

Workers report one unit of progress per epoch and per evaluation (:mod:`ccmbrl.sweep.cells`).
The work functions are looked up on the :mod:`ccmbrl.sweep` package by name, so that they can be
replaced there (the tests do).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ccmbrl.sweep import cells


def _work(fn_name: str):
    """``ccmbrl.sweep.<fn_name>`` (``run_base`` / ``run_cell``)."""
    import ccmbrl.sweep

    return getattr(ccmbrl.sweep, fn_name)


def _map(fn_name: str, specs: list[dict], backend: str, workers: int, bar: Any) -> list:
    """Run ``fn_name`` (``"run_base"`` / ``"run_cell"``) on every spec with the chosen backend.

    Workers report one unit of progress per epoch and per evaluation to ``bar`` (a tqdm bar);
    the Ray backend reports whole tasks.
    """
    if not specs:
        return []
    fn = _work(fn_name)
    if backend == "ray":
        results = _map_ray(fn_name, specs, workers)
        bar.update(sum(int(s["units"]) for s in specs))
        return results
    if min(workers, len(specs)) <= 1:  # inline: no process start-up, easiest to debug
        import torch

        threads, saved = torch.get_num_threads(), cells._PROGRESS
        cells._PROGRESS = bar.update
        try:
            return [fn(spec) for spec in specs]
        finally:
            cells._PROGRESS = saved
            torch.set_num_threads(threads)
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor, wait

    ctx = mp.get_context("spawn")  # spawn: a forked torch process can deadlock in OpenMP
    progress = ctx.Queue()
    with ProcessPoolExecutor(
        min(workers, len(specs)),
        mp_context=ctx,
        initializer=cells._init_worker,
        initargs=(progress,),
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

    result = _work(fn_name)(specs[config["index"]])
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
