"""Planners on the StateOracle, PCC swing-up: the true reward (OBJ=ret, default) or the
oracle's quadratic cost (OBJ=quad); DT sets the time step (default 0.1).

OBJ=quad python benchmarks/experiments/planners_oracle.py icem,horizon=30 cem,horizon=30,noise_beta=2.0
"""

import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.planning import RewardObjective, StateOracle, make_planner

torch.set_num_threads(1)
dt = float(os.environ.get("DT", 0.1))
steps = int(round(5.0 / dt))
env = gym.make("ccmbrl/PixelPendulum-v1", dt=dt)
prot = ev.get_protocol("pendulum-swingup")
oracle = StateOracle(env=env)
cost = (
    RewardObjective(oracle)
    if os.environ.get("OBJ", "ret") == "ret"
    else ev.oracle_cost(oracle, env, prot)
)
for spec in sys.argv[1:]:
    name, *kv = spec.split(",")
    kw = {k: (float(v) if "." in v else int(v)) for k, v in (x.split("=") for x in kv)}
    pl = make_planner(name, seed=0, **kw)
    t = time.perf_counter()
    r = ev.evaluate_control(
        oracle,
        env,
        pl,
        prot,
        latent_fn=ev.oracle_latent_fn(oracle),
        cost=cost,
        steps=steps,
        n_starts=10,
    )
    print(
        f"dt {dt} {os.environ.get('OBJ', 'ret')} {spec:50s} tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  {(time.perf_counter() - t) / steps / 10 * 1000:.1f} ms/step",
        flush=True,
    )
