"""FrameAE on the pixel cart-pole trained on states whose pole angle spans a wider box.

The hypothesis: inside CartPole-v1's termination box (|θ| ≤ 12°) the pole's tip moves ±5 of 80
pixels while the cart moves ±40, so reconstruction never needs the pole. Training on a wider pole
box (``--theta-max``, radians) makes the pole's pixels matter; the probe is read on held-out data
of the default box, and control is scored from the ``cartpole`` protocol's near-upright starts.

python benchmarks/experiments/cartpole_sampler.py --theta-max 1.5708 model.epochs=8 \
    'model.kwargs={"configuration": ["linear", "angle"]}'
"""

import time

import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl.envs import box_sampler, register_state_sampler

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelCartPole-v1"),
    data=xp.DataSpec(n=15_000),
    model=xp.ModelSpec("FrameAE", epochs=8),
    planner=xp.PlannerSpec("icem", horizon=50),
    protocol=xp.ProtocolSpec("cartpole"),
)

parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--theta-max", type=float, default=0.2095, help="pole box half-width (rad)")
parser.add_argument("--save", default=None, help="save the trained model here (for diagnosis)")
torch.set_num_threads(1)
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
held_out = xp.make_dataset(spec.override("data.n=2000", "data.seed=1"), env)  # the default box
t = args.theta_max
register_state_sampler("CartPole-v1", box_sampler([-2.4, -2.0, -t, -2.5], [2.4, 2.0, t, 2.5]))
ds = xp.make_dataset(spec, env)
model = xp.build_model(spec, env)
t0 = time.perf_counter()
xp.train(spec, model, ds)
print(f"train {time.perf_counter() - t0:.0f} s", flush=True)
if args.save:
    print("saved", model.save(args.save), flush=True)
probe = xp.probe(model, held_out)["quadratic"]
print({k: round(v, 3) for k, v in probe.items()}, flush=True)
r = xp.score(spec, model, env)
print(f"theta_max {t} {spec.model.kwargs} time in goal {r['time_in_goal']:.3f} "
      f"± {np.std(r['time_in_goal_per_start']):.2f}")  # fmt: skip
