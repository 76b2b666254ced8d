"""Dataset speed: ``collect()`` of 15k uniform pendulum transitions, save and load.

The baseline, measured in the same run, is the straightforward loop a user would write with
Gymnasium's own rendering chain: per transition, put the env in the state, render the two frames
through render → gray → resize → stack, and step (timed on a subset and scaled per transition).
Figures are medians over repeats. Writes benchmarks/results/data.json.

    .venv/bin/python benchmarks/bench_data.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from _common import write_result

import ccmbrl
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.envs import PixelObservation, get_state_sampler, reset_to_state

TARGET_S = 1.0


def median_time(fn, repeats: int, clock=time.perf_counter) -> float:
    """Median time of ``fn()`` over ``repeats`` calls (wall clock, or e.g. process CPU time)."""
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append(clock() - start)
    return statistics.median(times)


def gym_chain_per_transition(n: int) -> float:
    """Seconds per uniform transition through Gymnasium's render chain (the naive way)."""
    env = PixelObservation(gym.make("Pendulum-v1", render_mode="rgb_array"), size=(48, 48))
    rng = np.random.default_rng(0)
    states = get_state_sampler("Pendulum-v1")(rng, n)
    actions = rng.uniform(-2, 2, size=(n, 2, 1)).astype(np.float32)
    start = time.perf_counter()
    for s, (a0, a1) in zip(states, actions):
        reset_to_state(env, s)
        env.step(a0)  # the previous frame, one random action before the current state
        env.step(a1)
    return (time.perf_counter() - start) / n


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one repeat, fewer baseline steps")
    args = parser.parse_args()
    n, repeats = 15_000, (1 if args.quick else 3)
    env_id = "ccmbrl/PixelPendulum-v1"

    collect(env_id, 200, seed=0)  # warm caches (renderer background, imports)
    t_collect = median_time(lambda: collect(env_id, n, seed=0), repeats)
    # CPU time of this process: what the machine's load from other jobs does not inflate
    cpu_collect = median_time(lambda: collect(env_id, n, seed=0), repeats, time.process_time)
    per_naive = gym_chain_per_transition(20 if args.quick else 100)
    t_naive = per_naive * n
    ds = collect(env_id, n, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        t_save = median_time(lambda: ds.save(Path(tmp) / "pendulum"), repeats)
        t_load = median_time(lambda: TransitionDataset.load(Path(tmp) / "pendulum"), repeats)
        size_mb = sum(f.stat().st_size for f in (Path(tmp) / "pendulum").iterdir()) / 1e6

    print(
        f"collect {n} uniform pendulum transitions: {t_collect:.3f} s wall, {cpu_collect:.3f} s "
        f"CPU (target <= {TARGET_S} s); load average {os.getloadavg()[0]:.1f} on "
        f"{os.cpu_count()} cores"
    )
    print(f"naive loop through Gymnasium's render chain: {t_naive:.1f} s (extrapolated)")
    print(f"speedup: {t_naive / t_collect:.0f}x")
    print(f"save {size_mb:.0f} MB: {t_save:.3f} s   load (memory-mapped): {t_load:.4f} s")

    out = {
        "topic": "data",
        "command": "python benchmarks/bench_data.py" + (" --quick" if args.quick else ""),
        "quick": args.quick,
        "ccmbrl_version": ccmbrl.__version__,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "repeats": repeats,
        "results": {
            "n": n,
            "collect_s": t_collect,
            "collect_cpu_s": cpu_collect,
            "load_average": os.getloadavg()[0],
            "cpu_count": os.cpu_count(),
            "naive_gym_chain_s": t_naive,
            "speedup": t_naive / t_collect,
            "save_s": t_save,
            "load_s": t_load,
            "dataset_mb": size_mb,
        },
        "summary": [
            dict(
                name="collect 15k uniform pendulum (wall)",
                value=t_collect,
                unit="s",
                target=f"<= {TARGET_S}",
                ok=bool(t_collect <= TARGET_S),
            ),
            dict(
                name="collect 15k uniform pendulum (CPU)",
                value=cpu_collect,
                unit="s",
                target=f"<= {TARGET_S}",
                ok=bool(cpu_collect <= TARGET_S),
            ),
            dict(name="collect speedup vs gym chain loop", value=t_naive / t_collect, unit="x"),
        ],
    }
    write_result("data", out)


if __name__ == "__main__":
    main()
