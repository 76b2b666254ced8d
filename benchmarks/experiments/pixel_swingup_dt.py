"""FrameAE with its recipe (``train_model``) on N uniform pixel-pendulum transitions at time step
DT, then the swing-up protocol at that step (2 s horizon, 5 s episodes, 10 starts).

python benchmarks/experiments/pixel_swingup_dt.py DT N ['{"velocity": "difference"}']

Measured: the angle vs chord-difference velocity offline (docs/why-control.md, "What did not help").
"""

import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import FrameAE
from ccmbrl.planning import RewardObjective, make_planner
from ccmbrl.recipes import train_model

torch.set_num_threads(1)
dt, n = float(sys.argv[1]), int(sys.argv[2])
kw = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
env = gym.make("ccmbrl/PixelPendulum-v1", dt=dt)
ds = collect(env, n, seed=0)
torch.manual_seed(0)
model = FrameAE.for_env(env, **kw)
t = time.perf_counter()
train_model(model, ds, seed=0)
print(f"train {time.perf_counter() - t:.0f} s", flush=True)
model.eval()
probe = ev.probe_r2(model, collect(env, 2000, seed=1), quadratic=True)
print({k: round(v, 3) for k, v in probe.items()}, flush=True)
planner = make_planner("icem", horizon=int(round(2.0 / dt)), seed=0)
r = ev.evaluate_control(
    model,
    env,
    planner,
    "pendulum-swingup",
    cost=RewardObjective(model),
    steps=int(round(5.0 / dt)),
    n_starts=10,
)
spread = np.std(r["time_in_goal_per_start"])
print(
    f"dt {dt} n {n} {kw}: time in goal {r['time_in_goal']:.3f} ± {spread:.2f}, return {r['return']:.1f}"
)
