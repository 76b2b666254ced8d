"""Refit a saved FrameAE's inner dynamics with other MLP arguments, then the swing-up protocol.

Each spec is ``[DYNAMICS_KWARGS, [PLANNER_KWARGS, ...]]`` (JSON); ms/step includes the env and
the encoder. A FrameAE saved by ``SAVE=fae.pt python pixel_model.py ...`` is the input:

python benchmarks/experiments/pixel_dynamics.py fae.pt 1 \
    '[{"activation": "silu", "head_hidden": 128}, [{}]]' '[{"activation": "relu"}, [{}]]'
"""

import copy
import json
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import MLP, WorldModel
from ccmbrl.planning import RewardObjective, make_planner

torch.set_num_threads(1)
path, seed = sys.argv[1], int(sys.argv[2])
env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
ds = collect(env, 15000, seed=seed)
base = WorldModel.load(path)
prot = ev.get_protocol("pendulum-swingup")
for spec in sys.argv[3:]:
    dkw, pkws = json.loads(spec)
    m = copy.deepcopy(base)
    m.dynamics_kwargs = dkw
    torch.manual_seed(seed)
    m.dynamics = MLP((2 * m.position_dim,), m.action_dim, **dkw)
    t = time.perf_counter()
    m.fit_dynamics(ds, epochs=60, seed=seed)
    fit_s = time.perf_counter() - t
    m.eval()
    for pkw in pkws:
        pl = make_planner("icem", horizon=20, seed=0, **pkw)
        t = time.perf_counter()
        r = ev.evaluate_control(m, env, pl, prot, cost=RewardObjective(m), steps=50, n_starts=10)
        ms = 1000 * (time.perf_counter() - t) / 500
        tig, sd = r["time_in_goal"], np.std(r["time_in_goal_per_start"])
        print(f"{dkw} {pkw}: tig {tig:.3f} ± {sd:.2f} {ms:.1f} ms/step [fit {fit_s:.0f} s]")
