"""The terminal value's fit cost per gradient step (``ccmbrl.planning.fit_value``), by its size.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_value.py [--quick]``; writes
``benchmarks/results/value.json``. One step of ``fit_value`` evaluates the twin Q-networks on
every candidate action twice (the bootstrapped target at ``z'`` and the state-value network's
target at ``z``), so a Box action's 16 candidates make it about 16 × a plain TD step. Measured
on a 3-D latent with a 1-D Box action (the pixel pendulum's angle code), batch 256, one torch
thread: the default size (hidden 256, 16 candidates) against smaller networks and fewer
candidates, each a median over interleaved repeats, with its ratio to the default in the same
run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from _common import write_result

from ccmbrl.data import TransitionDataset
from ccmbrl.models import MLP
from ccmbrl.planning import fit_value

#: The sizes timed: the default first (the ratios' baseline).
VARIANTS = {
    "default (hidden 256, 16 candidates)": {},
    "hidden 128": {"hidden": 128},
    "8 candidates": {"candidates": 8},
    "hidden 128, 8 candidates": {"hidden": 128, "candidates": 8},
}


def dataset(n: int = 4096, seed: int = 0) -> TransitionDataset:
    """Random transitions of a 3-D state with a 1-D Box action and a reward."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    a = rng.uniform(-2, 2, (n, 1)).astype(np.float32)
    nxt = np.clip(x + 0.1 * a, -1, 1)
    return TransitionDataset.from_tensors(
        obs=torch.as_tensor(x),
        action=torch.as_tensor(a),
        next_obs=torch.as_tensor(nxt),
        reward=torch.as_tensor(-(x[:, 0] ** 2)),
        terminated=torch.zeros(n, dtype=torch.bool),
        observation_space=gym.spaces.Box(-1.0, 1.0, (3,), np.float32),
        action_space=gym.spaces.Box(-2.0, 2.0, (1,), np.float32),
    )


def main() -> None:
    """Measure, print and write the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small smoke run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps, repeats = (5, 1) if args.quick else (100, 3)
    ds = dataset()
    model = MLP.for_spaces(ds.observation_space, ds.action_space)
    samples: dict[str, list[float]] = {k: [] for k in VARIANTS}
    for _ in range(repeats):  # interleaved, so a drift of the machine's load hits all alike
        for name, kw in VARIANTS.items():
            t0 = time.perf_counter()
            fit_value(model, ds, steps=steps, seed=0, **kw)
            samples[name].append((time.perf_counter() - t0) / steps)
    base = statistics.median(samples[next(iter(VARIANTS))])
    rows = []
    for name, s in samples.items():
        ratio = statistics.median(s) / base
        ms = 1000 * statistics.median(s)
        rows.append({"variant": name, "ms_per_step": ms, "ratio_to_default": ratio})
        print(f"  {name:36s} {ms:7.2f} ms/step  ×{ratio:.2f} of the default")
    result = {
        "steps": steps,
        "repeats": repeats,
        "rows": rows,
        "summary": [
            {
                "name": f"fit_value step, {r['variant']}",
                "value": round(r["ms_per_step"], 2),
                "unit": "ms",
            }
            for r in rows
        ],
    }
    print(json.dumps(result["rows"], indent=1))
    write_result("value", result)


if __name__ == "__main__":
    main()
