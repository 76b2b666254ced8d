"""β refits of a saved FrameAE's latent dynamics (``pixel_model.py --save PATH`` saves one): each β
refits the dynamics on the frozen encoder (``experiment.refit_dynamics``, 60 epochs), then runs the
PCC swing-up (iCEM, horizon 20, 10 starts × 50 steps) and prints ln det W beside it.

python benchmarks/experiments/beta_sweep.py --model fae.pt --betas 0,0.0001,0.001,0.005,0.05 seeds=[1]

The data (15,000 uniform transitions at dt = 0.1) and the refits are seeded with the spec's seed;
the planner and the start states with 0.
"""

import copy
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl import experiment as xp
from ccmbrl.models import WorldModel

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    data=xp.DataSpec(n=15_000),
    model=xp.ModelSpec("FrameAE", dynamics_epochs=60),
    planner=xp.PlannerSpec("icem", horizon=20, seed=0),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10, steps=50, seed=0),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--model", required=True, help="a saved FrameAE (WorldModel.save)")
parser.add_argument("--betas", required=True, help="comma-separated β values, e.g. 0,0.005,0.05")
spec, args = xp.spec_from_argv(parser)
betas = [float(b) for b in args.betas.split(",")]
env: gym.Env = xp.make_env(spec)
ds = xp.make_dataset(spec, env)
base = WorldModel.load(args.model)
for beta in betas:
    row = spec.replace(controllability=xp.ControllabilitySpec(beta))
    m = copy.deepcopy(base)
    t = time.perf_counter()
    h = xp.refit_dynamics(row, m, ds)
    fs = time.perf_counter() - t
    m.eval()
    c = ev.model_controllability(m, ds)
    r = xp.score(row, m, env)
    print(
        f"beta {beta:g}: tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  return {r['return']:.1f}  ln det W {c['log_det_W']:.2f}  ln lmin W {c['log_min_eig_W']:.2f}  dyn mse {h[-1]['train/dynamics_mse']:.4f} [fit {fs:.0f} s]",
        flush=True,
    )
