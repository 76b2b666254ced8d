"""Control quality in one table: oracle / learned on state / learned on pixels, same protocol.

Every row is driven by the same planner (``MPCAgent``'s default, ``icem`` at the task's default
horizon) on the same objective (the env's own return: the oracle's true reward, the learned
models' reward heads), through the same closed-loop runner (``ccmbrl.evaluation.evaluate_control``)
on the same start states:

- pendulum swing-up (PCC starts |θ| ∈ [0.9π, 0.95π] from upright at rest, both signs; goal
  |θ| ≤ π/6; dt = 0.1, 50 steps = 5 s), each row also as a fraction of the *physical limit*,
  which this script computes itself: the fewest steps from each start into the goal under
  |u| ≤ 2 (a search over bang-bang torque sequences with up to three switches on the true
  dynamics), so time-in-goal can be at most ``(steps − n_min + 1) / steps``;
- cart-pole balance (the ``cartpole`` protocol, 50 steps), as a fraction of the oracle's.

Rows: ``StateOracle`` (true dynamics and reward), ``MLP`` (learned on the true state from 15,000
uniform transitions), ``FrameAE`` (learned from two 48×48 frames, 15,000 transitions, the
default pixel model and recipe), and ``E2C`` (the paper's model on its latent quadratic cost).
Training wall time and ms per planning step (1 thread) beside each. Writes
benchmarks/results/control.json.

    .venv/bin/python benchmarks/bench_control.py [--quick] [--no-e2c] [--seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np
import torch
from _common import write_result

import ccmbrl
from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import E2C, MLP, FrameAE
from ccmbrl.oracle import swingup_limit
from ccmbrl.planning import RewardObjective, StateOracle, make_planner
from ccmbrl.recipes import train_model
from ccmbrl.tasks import get_task

DEFAULT_PLANNER = "icem"  # MPCAgent's default
TARGETS = {  # issues 8 and 9
    "oracle_swingup": 0.60,
    "state_vs_oracle": 0.90,
    "pixel_swingup": 0.45,
    "cartpole_state_vs_oracle": 0.95,
    "cartpole_pixel_vs_oracle": 0.90,
}


def evaluate_row(name, model, env, protocol, steps, n_starts, *, latent_fn=None, cost=None):
    task = get_task(protocol.base_id)
    horizon = task.default_horizon(task.env_dt(env))
    planner = make_planner(DEFAULT_PLANNER, horizon=horizon, seed=0)
    t = time.perf_counter()
    if isinstance(model, StateOracle):  # built where every entry point builds it
        ctrl = ev.oracle_controller(env, protocol, planner, objective="return", oracle=model)
        res = ev.evaluate_controller(ctrl, env, protocol, steps=steps, n_starts=n_starts)
    else:
        cost = RewardObjective(model) if cost is None else cost
        res = ev.evaluate_control(model, env, planner, protocol, latent_fn=latent_fn, cost=cost,
                                  steps=steps, n_starts=n_starts)  # fmt: skip
    res["ms_per_step"] = 1000 * (time.perf_counter() - t) / (steps * n_starts)
    res["horizon"] = horizon
    return res


def run_task(env_id, protocol_name, dt, n_data, steps, n_starts, args):
    env = gym.make(env_id, **({"dt": dt} if dt else {}))
    protocol = ev.get_protocol(protocol_name)
    oracle = StateOracle(env=env)
    rows = {}
    rows["StateOracle"] = evaluate_row("oracle", oracle, env, protocol, steps, n_starts)
    rows["StateOracle"]["train_s"] = 0.0
    ds = collect(env, n_data, seed=args.seed)

    torch.manual_seed(args.seed)
    mlp = MLP.for_spaces(
        gym.spaces.Box(-np.inf, np.inf, (oracle.latent_dim,)), env.action_space,
        **MLP.task_defaults(get_task(env)),
    )  # fmt: skip
    t = time.perf_counter()
    train_model(mlp, oracle.state_dataset(ds), seed=args.seed, epochs=5 if args.quick else None)
    mlp.eval()
    rows["MLP (state)"] = evaluate_row(
        "mlp", mlp, env, protocol, steps, n_starts, latent_fn=ev.oracle_latent_fn(oracle)
    )
    rows["MLP (state)"]["train_s"] = time.perf_counter() - t

    torch.manual_seed(args.seed)
    fae = FrameAE.for_env(env, **FrameAE.task_defaults(get_task(env)))
    t = time.perf_counter()
    quick = dict(epochs=1, dynamics_epochs=2) if args.quick else {}
    train_model(fae, ds, seed=args.seed, **quick)
    fae.eval()
    train_s = time.perf_counter() - t
    rows["FrameAE (pixels)"] = evaluate_row("frame_ae", fae, env, protocol, steps, n_starts)
    rows["FrameAE (pixels)"]["train_s"] = train_s

    if not args.no_e2c:
        torch.manual_seed(args.seed)
        e2c = E2C.for_env(env)
        t = time.perf_counter()
        train_model(e2c, ds, seed=args.seed, epochs=1 if args.quick else None)
        e2c.eval()
        train_s = time.perf_counter() - t
        goal = ev.goal_latent(env, get_task(env).goal(), ev.encoder_latent_fn(e2c))
        from ccmbrl.planning import QuadraticCost

        cost = QuadraticCost(goal, Q=protocol.q, R=protocol.r)
        rows["E2C (pixels, quadratic)"] = evaluate_row(
            "e2c", e2c, env, protocol, steps, n_starts, cost=cost
        )
        rows["E2C (pixels, quadratic)"]["train_s"] = train_s
    env.close()
    return rows, oracle, protocol


def main() -> None:
    """Train the models, run every row, print the tables and write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny budget (smoke run)")
    parser.add_argument("--no-e2c", action="store_true", help="skip the E2C row (slow to train)")
    parser.add_argument("--seed", type=int, default=0, help="seed of data and models")
    args = parser.parse_args()
    torch.set_num_threads(1)  # measured: planning is fastest on 1 thread (docs/planners.md)
    n_data = 1_000 if args.quick else 15_000
    n_starts, steps = (2, 10) if args.quick else (10, 50)

    out = {"topic": "control", "quick": args.quick, "seed": args.seed, "tasks": {}}
    summary = []
    t0 = time.perf_counter()
    rows, oracle, protocol = run_task(
        "ccmbrl/PixelPendulum-v1", "pendulum-swingup", 0.1, n_data, steps, n_starts, args
    )
    limits = swingup_limit(oracle, protocol.start_states(0, n_starts), steps, protocol.goal_radius)
    limit = float(np.mean(limits))
    print(f"\nPendulum swing-up (dt 0.1, {steps} steps, {n_starts} starts); physical limit "
          f"{limit:.3f} (per start {min(limits):.2f}–{max(limits):.2f})")  # fmt: skip
    table = []
    for name, r in rows.items():
        tig = r["time_in_goal"]
        frac = tig / limit if limit > 0 else float("nan")
        table.append(dict(model=name, time_in_goal=tig, fraction_of_limit=frac,
                          time_in_goal_std=float(np.std(r["time_in_goal_per_start"])),
                          time_in_goal_median=statistics.median(r["time_in_goal_per_start"]),
                          ret=r["return"], ms_per_step=r["ms_per_step"], train_s=r["train_s"],
                          horizon=r["horizon"]))  # fmt: skip
        print(f"  {name:26s} time in goal {tig:.3f} ± {table[-1]['time_in_goal_std']:.2f} "
              f"({frac:5.1%} of limit)  return {r['return']:8.1f}  "
              f"{r['ms_per_step']:5.1f} ms/step  [train {r['train_s']:.0f} s]")  # fmt: skip
    out["tasks"]["pendulum-swingup"] = {"limit": limit, "limits": limits, "rows": table}
    oracle_tig = rows["StateOracle"]["time_in_goal"]
    state_tig = rows["MLP (state)"]["time_in_goal"]
    pixel_tig = rows["FrameAE (pixels)"]["time_in_goal"]
    summary += [
        dict(name="swing-up oracle time-in-goal", value=oracle_tig, unit="",
             target=f">= {TARGETS['oracle_swingup']}", ok=oracle_tig >= TARGETS["oracle_swingup"]),
        dict(name="swing-up oracle ms/step (1 thread)", value=rows["StateOracle"]["ms_per_step"],
             unit="ms", target="<= 20", ok=rows["StateOracle"]["ms_per_step"] <= 20),
        dict(name="swing-up learned-on-state / oracle", value=state_tig / max(oracle_tig, 1e-9),
             unit="x", target=f">= {TARGETS['state_vs_oracle']}",
             ok=state_tig >= TARGETS["state_vs_oracle"] * oracle_tig),
        dict(name="swing-up pixels (FrameAE) time-in-goal", value=pixel_tig, unit="",
             target=f">= {TARGETS['pixel_swingup']}", ok=pixel_tig >= TARGETS["pixel_swingup"]),
        dict(name="swing-up pixels train seconds", value=rows["FrameAE (pixels)"]["train_s"],
             unit="s", target="<= 1200", ok=rows["FrameAE (pixels)"]["train_s"] <= 1200),
        dict(name="swing-up pixels ms/step (1 thread)",
             value=rows["FrameAE (pixels)"]["ms_per_step"], unit="ms", target="<= 20",
             ok=rows["FrameAE (pixels)"]["ms_per_step"] <= 20),
    ]  # fmt: skip

    rows, _, _ = run_task("ccmbrl/PixelCartPole-v1", "cartpole", None, n_data, steps, n_starts,
                          argparse.Namespace(**{**vars(args), "no_e2c": True}))  # fmt: skip
    print(f"\nCart-pole balance ({steps} steps, {n_starts} starts)")
    table = []
    o = rows["StateOracle"]["time_in_goal"]
    for name, r in rows.items():
        tig = r["time_in_goal"]
        table.append(dict(model=name, time_in_goal=tig, fraction_of_oracle=tig / max(o, 1e-9),
                          ms_per_step=r["ms_per_step"], train_s=r["train_s"]))  # fmt: skip
        print(f"  {name:26s} time in goal {tig:.3f} ({tig / max(o, 1e-9):5.1%} of oracle)  "
              f"{r['ms_per_step']:5.1f} ms/step  [train {r['train_s']:.0f} s]")  # fmt: skip
    out["tasks"]["cartpole"] = {"rows": table}
    s_frac = rows["MLP (state)"]["time_in_goal"] / max(o, 1e-9)
    p_frac = rows["FrameAE (pixels)"]["time_in_goal"] / max(o, 1e-9)
    summary += [
        dict(name="cart-pole learned-on-state / oracle", value=s_frac, unit="x",
             target=f">= {TARGETS['cartpole_state_vs_oracle']}",
             ok=s_frac >= TARGETS["cartpole_state_vs_oracle"]),
        dict(name="cart-pole pixels (FrameAE) / oracle", value=p_frac, unit="x",
             target=f">= {TARGETS['cartpole_pixel_vs_oracle']}",
             ok=p_frac >= TARGETS["cartpole_pixel_vs_oracle"]),
    ]  # fmt: skip
    out.update(
        command="python benchmarks/bench_control.py" + (" --quick" if args.quick else ""),
        ccmbrl_version=ccmbrl.__version__,
        planner=DEFAULT_PLANNER,
        transitions=n_data,
        wall_s=time.perf_counter() - t0,
        summary=summary,
    )
    write_result("control", out)


if __name__ == "__main__":
    main()
