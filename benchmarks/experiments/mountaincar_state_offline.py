"""Why the state MLP trained on uniform MountainCarContinuous data does not reach the flag
(issue 17): its open-loop rollout of an energy-pumping policy (a = sign(v)) against the real env.

    OMP_NUM_THREADS=1 python benchmarks/experiments/mountaincar_state_offline.py [data.n=N] [--steps STEPS]

The MLP observes the true state (x, v) of N uniform transitions (seed 0) with its recipe; the
one-step error is read on 2,000 held-out transitions (seed 1).
"""

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelMountainCarContinuous-v0"),
    data=xp.DataSpec(n=15_000, held_out=2_000),
    model=xp.ModelSpec("MLP", observation="features"),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--steps", type=int, default=150, help="longest real trajectory (steps)")
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
mlp, sds, times = xp.trained_model(spec, env)
print(f"trained {times['train_s']:.0f} s")
# one-step error on held-out uniform transitions
ho = xp.model_dataset(spec, xp.make_dataset(spec, env, split="held_out"), env)
with torch.no_grad():
    a = torch.as_tensor(np.asarray(ho.action), dtype=torch.float32).reshape(len(ho), -1)
    pred = mlp.transition(torch.as_tensor(ho.obs), a)
err = (pred - torch.as_tensor(ho.next_obs)).abs()
dv = (torch.as_tensor(ho.next_obs) - torch.as_tensor(ho.obs)).abs()
print("1-step |err| mean x, v:", err.mean(0).tolist(), " |delta| mean:", dv.mean(0).tolist())
# open-loop: a = sign(v) from the real trajectory, replayed through the model
obs, info = env.reset(seed=0)
s_true, acts = [info["state"].copy()], []
for _ in range(args.steps):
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
