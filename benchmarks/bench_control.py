"""Control quality: PCC swing-up time-in-goal of a learned E2C model vs the StateOracle.

A pendulum E2C model is trained here (uniform data at the paper's dt = 0.1, a budget of a few
minutes), then the same CEM planner drives it and the StateOracle (true state, true physics)
through the same closed-loop runner (ccmbrl.evaluation.run_mpc) on the PCC swing-up protocol:
start |θ| ∈ [0.9π, 0.95π] from upright at rest, goal |θ| ≤ π/6, 100 steps, 10 start states.
Figures: mean (and median) time-in-goal over start states, and the ratio learned / oracle
(target ≥ 0.8). Writes benchmarks/results/control.json.

    .venv/bin/python benchmarks/bench_control.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import torch

import ccmbrl
from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import E2C
from ccmbrl.planning import StateOracle, make_planner
from ccmbrl.training import fit

RESULTS = Path(__file__).resolve().parent / "results"
TARGET_RATIO = 0.8
ENV_ID = "ccmbrl/PixelPendulum-v1"


def time_in_goal(model, env, protocol, n_starts, steps, *, oracle: bool, seed: int = 0) -> dict:
    """Time-in-goal per start state of ``model`` under CEM through the shared runner."""
    planner = make_planner("cem", horizon=protocol.horizon, seed=seed, num_samples=300,
                           iterations=5)  # fmt: skip
    kwargs = {}
    if oracle:
        kwargs = {"latent_fn": ev.oracle_latent_fn(model),
                  "cost": ev.oracle_cost(model, env, protocol)}  # fmt: skip
    start = time.perf_counter()
    res = ev.evaluate_control(model, env, planner, protocol, n_starts=n_starts, steps=steps,
                              seed=seed, **kwargs)  # fmt: skip
    res["seconds"] = time.perf_counter() - start
    return res


def main() -> None:
    """Train the model, measure both, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny budget (smoke run)")
    parser.add_argument("--beta", type=float, default=0.0, help="controllability weight β")
    args = parser.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(0)
    # batch 32 / lr 2e-3 as the pendulum sweep preset (ccmbrl.sweep.PRESETS): E2C leaves its
    # mean-image plateau within this budget only with small batches
    n_data, epochs = (1_000, 1) if args.quick else (10_000, 10)
    n_starts, steps = (1, 20) if args.quick else (10, 100)

    env = gym.make(ENV_ID, dt=0.1)
    protocol = ev.get_protocol("pendulum-swingup")
    t0 = time.perf_counter()
    ds = collect(env, n_data, seed=0)
    model = E2C.for_env(env)
    plugins = [ControllabilityLoss(beta=args.beta)] if args.beta > 0 else []
    fit(
        model, ds, plugins=plugins, epochs=epochs, batch_size=32, lr=2e-3, seed=0, progress_bar=True
    )
    model.eval()
    train_s = time.perf_counter() - t0

    learned = time_in_goal(model, env, protocol, n_starts, steps, oracle=False)
    oracle = time_in_goal(StateOracle(env=env), env, protocol, n_starts, steps, oracle=True)
    ratio = learned["time_in_goal"] / oracle["time_in_goal"] if oracle["time_in_goal"] else 0.0
    rows = []
    for name, r in (("E2C (learned)", learned), ("StateOracle", oracle)):
        rows.append(dict(
            model=name,
            time_in_goal_mean=r["time_in_goal"],
            time_in_goal_median=statistics.median(r["time_in_goal_per_start"]),
            mpc_cost_mean=r["mpc_cost"],
            eval_seconds=r["seconds"],
        ))  # fmt: skip
        print(f"{name:14s} time in goal {r['time_in_goal']:.3f} (median "
              f"{rows[-1]['time_in_goal_median']:.3f})  MPC cost {r['mpc_cost']:.1f}  "
              f"[{r['seconds']:.0f} s]")  # fmt: skip
    print(f"ratio learned / oracle: {ratio:.3f} (target >= {TARGET_RATIO})  "
          f"[training {train_s:.0f} s: {n_data} transitions, {epochs} epochs]")  # fmt: skip

    out = {
        "topic": "control",
        "command": "python benchmarks/bench_control.py" + (" --quick" if args.quick else ""),
        "quick": args.quick,
        "ccmbrl_version": ccmbrl.__version__,
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "protocol": protocol.name,
        "planner": {
            "name": "cem",
            "horizon": protocol.horizon,
            "num_samples": 300,
            "iterations": 5,
        },  # fmt: skip
        "budget": {
            "transitions": n_data,
            "epochs": epochs,
            "batch_size": 32,
            "lr": 2e-3,
            "beta": args.beta,
            "train_seconds": train_s,
            "n_starts": n_starts,
            "steps": steps,
        },  # fmt: skip
        "results": rows,
        "summary": [
            dict(
                name="swing-up time-in-goal, learned / oracle",
                value=ratio,
                unit="x",
                target=f">= {TARGET_RATIO}",
                ok=ratio >= TARGET_RATIO,
            )
        ],  # fmt: skip
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    tmp = RESULTS / ".control.json.tmp"
    tmp.write_text(json.dumps(out, indent=1))
    tmp.replace(RESULTS / "control.json")


if __name__ == "__main__":
    main()
