import copy
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models import WorldModel
from ccmbrl.planning import RewardObjective, make_planner

torch.set_num_threads(1)
path, seed = sys.argv[1], int(sys.argv[2])
betas = [float(b) for b in sys.argv[3].split(",")]
env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
ds = collect(env, 15000, seed=seed)
base = WorldModel.load(path)
prot = ev.get_protocol("pendulum-swingup")
for beta in betas:
    m = copy.deepcopy(base)
    t = time.perf_counter()
    h = m.fit_dynamics(ds, epochs=60, seed=seed, plugins=[ControllabilityLoss(beta=beta)])
    fs = time.perf_counter() - t
    m.eval()
    c = ev.model_controllability(m, ds)
    pl = make_planner("icem", horizon=20, seed=0)
    r = ev.evaluate_control(m, env, pl, prot, cost=RewardObjective(m), steps=50, n_starts=10)
    print(
        f"beta {beta:g}: tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  return {r['return']:.1f}  ln det W {c['log_det_W']:.2f}  ln lmin W {c['log_min_eig_W']:.2f}  dyn mse {h[-1]['train/dynamics_mse']:.4f} [fit {fs:.0f} s]",
        flush=True,
    )
