"""Pixel-env speed: the fast state renderer vs Gymnasium's render → gray → resize → stack chain.

Both run the same base env, same size and frame count, in this process; figures are medians over
repeats. Writes benchmarks/results/envs.json.

    .venv/bin/python benchmarks/bench_envs.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from _common import write_result

import ccmbrl
from ccmbrl.envs import BUILTIN_PIXEL_ENVS, PixelObservation, get_state_sampler, render_states

TARGET_SPEEDUP = 100.0


def steps_per_second(env: gym.Env, steps: int, repeats: int, seed: int = 0) -> float:
    """Median steps/s of ``steps`` random steps (resets included when an episode ends)."""
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    rates = []
    for r in range(repeats):
        env.reset(seed=seed + r)
        start = time.perf_counter()
        for a in actions:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()
        rates.append(steps / (time.perf_counter() - start))
    return statistics.median(rates)


def frames_per_second(base_id: str, size: tuple[int, int], n: int, repeats: int) -> float:
    """Median frames/s of the batched renderer on ``n`` states from the env's state box."""
    states = get_state_sampler(base_id)(np.random.default_rng(0), n)
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        render_states(base_id, states, size)
        rates.append(n / (time.perf_counter() - start))
    return statistics.median(rates)


def main() -> None:
    """Run the benchmark and write its JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and envs (smoke run)")
    args = parser.parse_args()
    ids = list(BUILTIN_PIXEL_ENVS)[:2] if args.quick else list(BUILTIN_PIXEL_ENVS)
    fast_steps, slow_steps = (500, 50) if args.quick else (5000, 300)
    repeats = 1 if args.quick else 3
    torch.set_num_threads(1)

    rows = []
    for env_id in ids:
        base_id, size = BUILTIN_PIXEL_ENVS[env_id]
        fast = steps_per_second(gym.make(env_id), fast_steps, repeats)
        chain = PixelObservation(gym.make(base_id, render_mode="rgb_array"), size=size, frames=2)
        slow = steps_per_second(chain, slow_steps, repeats)
        chain.close()
        fps = frames_per_second(base_id, size, 2000 if args.quick else 20000, repeats)
        rows.append(
            dict(
                env_id=env_id,
                size=list(size),
                fast_steps_per_s=fast,
                gym_chain_steps_per_s=slow,
                speedup=fast / slow,
                batched_frames_per_s=fps,
                target_speedup=TARGET_SPEEDUP,
                meets_target=bool(fast / slow >= TARGET_SPEEDUP),
            )
        )
        print(
            f"{env_id:40s} fast {fast:10.0f} steps/s   gym chain {slow:7.0f} steps/s   "
            f"speedup {fast / slow:6.1f}x (target >= {TARGET_SPEEDUP:.0f}x)   "
            f"batched render {fps:9.0f} frames/s"
        )

    out = {
        "topic": "envs",
        "command": "python benchmarks/bench_envs.py" + (" --quick" if args.quick else ""),
        "quick": args.quick,
        "ccmbrl_version": ccmbrl.__version__,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "repeats": repeats,
        "load_average": os.getloadavg()[0],
        "cpu_count": os.cpu_count(),
        "results": rows,
        "summary": [
            dict(
                name=f"{r['env_id']} speedup vs gym chain",
                value=r["speedup"],
                unit="x",
                target=f">= {TARGET_SPEEDUP:.0f}",
                ok=r["meets_target"],
            )
            for r in rows
        ],
    }
    write_result("envs", out)


if __name__ == "__main__":
    main()
