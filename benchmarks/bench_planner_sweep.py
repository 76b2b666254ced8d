"""Planner × horizon × samples on the pendulum swing-up, on the true and on learned dynamics.

Each configuration drives the same 10 PCC swing-up starts (|θ| ∈ [0.9π, 0.95π] at rest, both
signs; dt = 0.1, 50 steps = 5 s; goal |θ| ≤ π/6) through ``ccmbrl.evaluation.evaluate_control``
on the env's own return (``RewardObjective``), with two dynamics models: the ``StateOracle``
(true physics, true reward) and an ``MLP`` learned on the true state from 15,000 uniform
transitions with its default recipe. Figures: mean time-in-goal and ms per planning step
(1 thread), and time-in-goal per ms. Writes benchmarks/results/planner_sweep.json.

    .venv/bin/python benchmarks/bench_planner_sweep.py [--quick]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from _common import write_result

from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import MLP
from ccmbrl.planning import RewardObjective, StateOracle, make_planner
from ccmbrl.recipes import train_model

#: (label, planner name, arguments): the classic CEM, its iCEM ablations, iCEM, MPPI.
CONFIGS = [
    ("CEM 500×5", "cem", {}),
    ("CEM 500×5 + coloured noise", "cem", {"noise_beta": 2.0}),
    ("CEM 500×5 + return best", "cem", {"return_best": True}),
    ("iCEM 300×3 (the default)", "icem", {}),
    ("iCEM 300×5", "icem", {"iterations": 5}),
    ("iCEM 500×5 (the old default)", "icem", {"num_samples": 500, "iterations": 5}),
    ("iCEM 1000×5", "icem", {"num_samples": 1000, "iterations": 5}),
    ("MPPI 500×3", "mppi", {"num_samples": 500, "iterations": 3}),
    (
        "MPPI 500×3 + coloured noise",
        "mppi",
        {"num_samples": 500, "iterations": 3, "noise_beta": 2.0},
    ),  # fmt: skip
    ("MPPI 1000×5", "mppi", {"num_samples": 1000, "iterations": 5}),
]
HORIZONS = (10, 20, 30)


def main() -> None:
    """Run the grid and print one table per model."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 configs, 2 starts (smoke run)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    configs, horizons = (CONFIGS[:1] + CONFIGS[3:4], (20,)) if args.quick else (CONFIGS, HORIZONS)
    n_starts, steps = (2, 10) if args.quick else (10, 50)
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    protocol = ev.get_protocol("pendulum-swingup")
    oracle = StateOracle(env=env)
    torch.manual_seed(0)
    ds = collect(env, 1_000 if args.quick else 15_000, seed=0)
    mlp = MLP.for_spaces(gym.spaces.Box(-np.inf, np.inf, (3,)), env.action_space)
    train_model(mlp, oracle.state_dataset(ds), seed=0, epochs=3 if args.quick else None)
    mlp.eval()
    latent_fn = ev.oracle_latent_fn(oracle)
    rows = []
    for model_name, model in (("StateOracle", oracle), ("MLP (learned on state)", mlp)):
        print(f"\n{model_name}: time-in-goal (ms/step)")
        print(f"  {'planner':32s}" + "".join(f"  H={h:<12d}" for h in horizons))
        for label, name, kwargs in configs:
            cells = []
            for h in horizons:
                planner = make_planner(name, horizon=h, seed=0, **kwargs)
                t = time.perf_counter()
                res = ev.evaluate_control(model, env, planner, protocol, latent_fn=latent_fn,
                                          cost=RewardObjective(model), steps=steps,
                                          n_starts=n_starts)  # fmt: skip
                ms = 1000 * (time.perf_counter() - t) / (steps * n_starts)
                tig = res["time_in_goal"]
                rows.append(dict(model=model_name, planner=label, horizon=h, time_in_goal=tig,
                                 ms_per_step=ms, tig_per_ms=tig / ms))  # fmt: skip
                cells.append(f"  {tig:.2f} ({ms:5.1f})")
            print(f"  {label:32s}" + "".join(cells), flush=True)
    write_result("planner_sweep", {
        "topic": "planner_sweep", "quick": args.quick, "protocol": protocol.name,
        "dt": 0.1, "steps": steps, "n_starts": n_starts, "results": rows,
        "command": "python benchmarks/bench_planner_sweep.py" + (" --quick" if args.quick else ""),
    })  # fmt: skip


if __name__ == "__main__":
    main()
