"""Planner speed: ms per action of each ccmbrl planner on the E2C pendulum model, vs torchrl.

The E2C pendulum model with the paper's conv stack (``E2C.for_env("ccmbrl/PixelPendulum-v1",
architecture="auto")``, untrained: timing does not depend on the weights) plans one action from a
latent. CEM is the issue's configuration (500
samples × horizon 10 × 5 iterations, 50 elites); the other planners use 500 samples / horizon 10
(iLQR: 10 iterations). The baseline is torchrl's ``CEMPlanner`` on the same ``transition`` and cost
(wrapped as a ``ModelBasedEnvBase``), in the same run and thread setting. Targets: CEM ≥ 3× faster
than torchrl and ≤ 10 ms/action. Writes benchmarks/results/planning.json.

    .venv/bin/python benchmarks/bench_planning.py [--quick] [--threads N]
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
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase
from torchrl.modules.planners import CEMPlanner

from ccmbrl.models import E2C
from ccmbrl.models.base import WorldModel
from ccmbrl.planning import (
    QuadraticCost,
    StateOracle,
    goal_state_for,
    make_planner,
)

ENV_ID = "ccmbrl/PixelPendulum-v1"
SAMPLES, HORIZON, ITERATIONS, ELITES = 500, 10, 5, 50
TARGET_SPEEDUP, TARGET_MS = 3.0, 10.0
PLANNER_CONFIGS = {
    "random": {"num_samples": SAMPLES},
    "cem": {"num_samples": SAMPLES, "num_elites": ELITES, "iterations": ITERATIONS},
    "mppi": {"num_samples": SAMPLES},
    "ilqr": {"iterations": 10},
}


class _LatentStep(nn.Module):
    """One torchrl step: next latent from the model, reward = −(the same quadratic step cost)."""

    def __init__(self, model: E2C, goal: torch.Tensor, q: float, r: float) -> None:
        super().__init__()
        self.model, self.goal, self.q, self.r = model, goal, q, r

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nz = self.model.transition(z, a)
        cost = self.q * (nz - self.goal).square().sum(-1, keepdim=True)
        return nz, -(cost + self.r * a.square().sum(-1, keepdim=True))


class LatentEnv(ModelBasedEnvBase):
    """The world model's latent dynamics as a torchrl model-based env (what CEMPlanner needs)."""

    def __init__(self, step: _LatentStep, latent_dim: int, action_dim: int) -> None:
        module = TensorDictModule(
            step,
            in_keys=["hidden_observation", "action"],
            out_keys=["hidden_observation", "reward"],
        )
        super().__init__(module, device="cpu")
        self.observation_spec = Composite(hidden_observation=Unbounded((latent_dim,)))
        self.state_spec = Composite(hidden_observation=Unbounded((latent_dim,)))
        self.action_spec = Bounded(-1.0, 1.0, (action_dim,))
        self.reward_spec = Unbounded((1,))

    def _reset(self, tensordict: TensorDict | None = None, **kwargs) -> TensorDict:
        batch = tensordict.batch_size if tensordict is not None else self.batch_size
        return TensorDict(
            {
                "hidden_observation": torch.zeros(
                    *batch, *self.observation_spec["hidden_observation"].shape
                )
            },
            batch_size=batch,
        )


def round_robin_ms(fns: dict, repeats: int, warmup: int) -> dict[str, float]:
    """Median wall time in ms of each ``fn()``, calling them in turn in every round.

    Interleaving keeps a drifting machine load from favouring whichever runs first.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


class LatentMLP(WorldModel):
    """A small 2-D latent MLP (ReLU 2×64, residual), like REFERENCE.md's planner timing model."""

    def __init__(self, latent_dim: int, action_dim: int) -> None:
        super().__init__((2, 48, 48), action_dim, latent_dim)
        torch.manual_seed(0)
        self.net = nn.Sequential(
            nn.Linear(latent_dim + action_dim, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(),
            nn.Linear(64, latent_dim),
        )  # fmt: skip

    def transition(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return z + self.net(torch.cat([z, a], -1))


def model_description(label: str, model: WorldModel) -> str:
    """One line naming the timed model."""
    if label == "e2c":
        return (
            f'E2C.for_env({ENV_ID!r}, architecture="auto") untrained, '
            f"latent {model.latent_dim}, hidden {model.hidden}"
        )
    return f"LatentMLP ReLU 2x64, latent {model.latent_dim}"


def time_model(model: WorldModel, space: gym.Space, repeats: int, warmup: int) -> dict:
    """ms/action of every ccmbrl planner and of torchrl's CEMPlanner on ``model``."""
    n, m = model.latent_dim, model.action_dim
    torch.manual_seed(0)
    goal, z = torch.randn(n), torch.randn(1, n)
    q, r = 1.0, 0.01
    cost = QuadraticCost(goal, Q=q, R=r)
    fns, configs = {}, {}
    for name, kw in PLANNER_CONFIGS.items():
        planner = make_planner(name, horizon=HORIZON, seed=0, **kw)
        fns[name] = lambda p=planner: p.plan(model, z, cost, space)
        configs[name] = {**kw, "horizon": HORIZON}
    env = LatentEnv(_LatentStep(model, goal, q, r), n, m)
    torchrl_cem = CEMPlanner(env, HORIZON, ITERATIONS, SAMPLES, ELITES)
    td = TensorDict({"hidden_observation": z.clone()}, batch_size=[1])

    def torchrl_plan() -> None:
        with torch.no_grad():
            torchrl_cem(td.clone())

    fns["torchrl_cem"] = torchrl_plan
    configs["torchrl_cem"] = {
        "num_candidates": SAMPLES,
        "top_k": ELITES,
        "optim_steps": ITERATIONS,
        "planning_horizon": HORIZON,
    }
    # The floor: CEM's model calls alone (iterations × horizon transitions of all samples).
    zs, acts = torch.randn(SAMPLES, n), torch.rand(SAMPLES, m) * 2 - 1

    def model_only() -> None:
        with torch.no_grad():
            for _ in range(ITERATIONS * HORIZON):
                model.transition(zs, acts)

    fns["cem_model_calls_only"] = model_only
    configs["cem_model_calls_only"] = {"transition_calls": ITERATIONS * HORIZON, "rows": SAMPLES}
    medians = round_robin_ms(fns, repeats, warmup)
    results = {k: {"ms_per_action": v, "config": configs[k]} for k, v in medians.items()}
    for name in PLANNER_CONFIGS:
        print(f"  ccmbrl {name:7s}      {medians[name]:8.2f} ms/action  (median of {repeats})")
    print(f"  (CEM's {ITERATIONS * HORIZON} transition calls alone: "
          f"{medians['cem_model_calls_only']:8.2f} ms)")  # fmt: skip
    med = medians["torchrl_cem"]
    speedup = med / results["cem"]["ms_per_action"]
    print(f"  torchrl CEMPlanner  {med:8.2f} ms/action  -> ccmbrl CEM is {speedup:.2f}x faster")
    return {"results": results, "cem_speedup_vs_torchrl": speedup}


def swing_up_time_in_goal(name: str, kw: dict, starts: int, steps: int) -> dict:
    """Control quality with perfect dynamics: StateOracle + planner on Gymnasium's Pendulum.

    PCC-style swing-up at the paper's dt = 0.1: start θ ∈ [0.9π, 0.95π] from upright at rest,
    horizon 10 (1 s), goal |θ| ≤ π/6; Q = diag(1, 1, 0.1) on
    (cos θ, sin θ, θ̇), R = 0.01. Returns the time-in-goal per start.
    """
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.dt = 0.1
    oracle = StateOracle(env=env)
    cost = QuadraticCost(oracle.state_to_latent(goal_state_for("Pendulum-v1")), Q=[1, 1, 0.1])
    # pinned at 10 (1 s), the horizon this row was recorded at; the task's default is now 20
    planner = make_planner(name, horizon=10, seed=0, **kw)
    fractions = []
    for theta0 in np.linspace(0.9 * np.pi, 0.95 * np.pi, starts):
        env.unwrapped.state = np.array([theta0, 0.0])
        planner.reset()
        inside = 0
        for _ in range(steps):
            z = oracle.state_to_latent(env.unwrapped.state.copy())[None]
            env.step(planner.plan(oracle, z, cost, env.action_space)[0])
            inside += abs((env.unwrapped.state[0] + np.pi) % (2 * np.pi) - np.pi) <= np.pi / 6
        fractions.append(inside / steps)
    env.close()
    return {"time_in_goal": float(np.mean(fractions)), "per_start": fractions, "steps": steps}


def main() -> None:
    """Time every planner and torchrl's CEM, print the figures, write the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="few repeats (smoke run)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per planner")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (1: planning is many small ops; threads only contend)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = args.repeats or (5 if args.quick else 40)
    warmup = 2 if args.quick else 5

    space = gym.make(ENV_ID).action_space
    models = {"e2c": E2C.for_env(ENV_ID, architecture="auto").eval(), "mlp": LatentMLP(2, 1)}
    sections = {}
    for label, model in models.items():
        print(f"-- {label}: {model_description(label, model)}")
        sections[label] = time_model(model, space, repeats, warmup)
    starts, steps = (2, 30) if args.quick else (4, 50)
    quality = {}
    print(f"-- swing-up with the StateOracle (dt 0.1, horizon 10, {starts} starts, {steps} steps)")
    for name, kw in PLANNER_CONFIGS.items():
        quality[name] = swing_up_time_in_goal(name, kw, starts, steps)
        print(f"  ccmbrl {name:7s} time-in-goal {quality[name]['time_in_goal']:.2f}")
    e2c = sections["e2c"]
    ok_speed = e2c["cem_speedup_vs_torchrl"] >= TARGET_SPEEDUP
    ok_ms = e2c["results"]["cem"]["ms_per_action"] <= TARGET_MS
    print(f"E2C: CEM speed-up over torchrl {e2c['cem_speedup_vs_torchrl']:.2f}x (target >= "
          f"{TARGET_SPEEDUP}x: {'met' if ok_speed else 'NOT met'}); CEM "
          f"{e2c['results']['cem']['ms_per_action']:.1f} ms/action (target <= {TARGET_MS}: "
          f"{'met' if ok_ms else 'NOT met'})")  # fmt: skip

    out = {
        "benchmark": "planning",
        "command": " ".join(["python", *sys.argv]),
        "models": {label: model_description(label, m) for label, m in models.items()},
        "quick": args.quick,
        "repeats": repeats,
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "platform": platform.platform(),
        "torch": torch.__version__,
        "sections": sections,
        "oracle_swing_up": quality,
        "targets": {
            "model": "e2c",
            "speedup": TARGET_SPEEDUP,
            "ms_per_action": TARGET_MS,
            "speedup_met": ok_speed,
            "ms_met": ok_ms,
        },  # fmt: skip
    }
    print(f"wrote {write_result('planning', out, indent=2)}")


if __name__ == "__main__":
    main()
