"""Why the state MLP trained on uniform MountainCarContinuous data does not reach the flag
(issue 17): its open-loop rollout of an energy-pumping policy (a = sign(v)) against the real env.

    OMP_NUM_THREADS=1 python benchmarks/experiments/mountaincar_state_offline.py [N] [STEPS]
"""

import sys
import time

import gymnasium as gym
import numpy as np
import torch

import ccmbrl  # noqa: F401
from ccmbrl.data import collect
from ccmbrl.models import MLP
from ccmbrl.recipes import train_model
from ccmbrl.tasks import get_task

torch.set_num_threads(1)
N = int(sys.argv[1]) if len(sys.argv) > 1 else 15_000
STEPS = int(sys.argv[2]) if len(sys.argv) > 2 else 150
env = gym.make("ccmbrl/PixelMountainCarContinuous-v0")
ds = collect(env, N, seed=0)
sys.path.insert(0, "benchmarks")
from bench_control import state_dataset  # noqa: E402

sds = state_dataset(ds, "MountainCarContinuous-v0")
torch.manual_seed(0)
mlp = MLP.for_spaces(sds.observation_space, env.action_space,
                     **MLP.task_defaults(get_task("MountainCarContinuous-v0")))  # fmt: skip
t = time.perf_counter()
train_model(mlp, sds, seed=0)
mlp.eval()
print(f"trained {time.perf_counter() - t:.0f} s")
# one-step error on held-out uniform transitions
ho = state_dataset(collect(env, 2000, seed=1), "MountainCarContinuous-v0")
with torch.no_grad():
    a = torch.as_tensor(np.asarray(ho.action), dtype=torch.float32).reshape(len(ho), -1)
    pred = mlp.transition(torch.as_tensor(ho.obs), a)
err = (pred - torch.as_tensor(ho.next_obs)).abs()
dv = (torch.as_tensor(ho.next_obs) - torch.as_tensor(ho.obs)).abs()
print("1-step |err| mean x, v:", err.mean(0).tolist(), " |delta| mean:", dv.mean(0).tolist())
# open-loop: a = sign(v) from the real trajectory, replayed through the model
obs, info = env.reset(seed=0)
s_true, acts = [info["state"].copy()], []
for _ in range(STEPS):
    act = np.array([1.0 if s_true[-1][1] >= 0 else -1.0], dtype=np.float32)
    obs, r, term, trunc, info = env.step(act)
    acts.append(act)
    s_true.append(info["state"].copy())
    if term:
        break
z = torch.as_tensor(s_true[0], dtype=torch.float32)[None]
s_model = [z[0].numpy().copy()]
with torch.no_grad():
    for act in acts:
        z = mlp.transition(z, torch.as_tensor(act)[None])
        s_model.append(z[0].numpy().copy())
s_true, s_model = np.array(s_true), np.array(s_model)
print(f"real: {len(acts)} steps, terminated {term}, max x {s_true[:, 0].max():.3f}")
for k in (10, 30, 50, 80, len(acts)):
    k = min(k, len(acts))
    print(
        f"  k={k:3d} true x {s_true[k, 0]: .3f} v {s_true[k, 1]: .4f}   "
        f"model x {s_model[k, 0]: .3f} v {s_model[k, 1]: .4f}"
    )
print(f"model max x over the same actions {s_model[:, 0].max():.3f}")
