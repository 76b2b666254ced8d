"""FrameAE on the pixel cart-pole: a position-code variant, then the `cartpole` protocol.

python benchmarks/experiments/cartpole_pixels.py '{"position_dim": 2}' 10
"""

import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch

import ccmbrl  # noqa: F401
from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import FrameAE
from ccmbrl.planning import RewardObjective, make_planner
from ccmbrl.recipes import train_model

torch.set_num_threads(1)
kwargs, epochs = json.loads(sys.argv[1]), int(sys.argv[2])
env = gym.make("ccmbrl/PixelCartPole-v1")
ds = collect(env, 15_000, seed=0)
torch.manual_seed(0)
model = FrameAE.for_env(env, **kwargs)
t = time.perf_counter()
train_model(model, ds, seed=0, epochs=epochs)
print(f"train {time.perf_counter() - t:.0f} s", flush=True)
model.eval()
probe = ev.probe_r2(model, collect(env, 2000, seed=1), quadratic=True)
print({k: round(v, 3) for k, v in probe.items()}, flush=True)
planner = make_planner("icem", horizon=10, seed=0)
r = ev.evaluate_control(model, env, planner, "cartpole", cost=RewardObjective(model))
print(f"{kwargs} time in goal {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}")
