"""How precise must a code be to balance the cart-pole? The oracle planned from noisy states.

A pixel code reads each state variable only up to an error: its held-out probe R² ``ρ`` < 1
(docs/why-control.md §8: the best pooled codes read sin θ at 0.72 and θ̇ at 0.66). Planning on the
*true* dynamics and reward from the true state plus independent Gaussian noise of that size,
``σ √(1 − ρ)`` per variable (``σ``: the variable's spread in the held-out data of the env's
sampler, the probe's denominator), says how well a code whose error were such noise could
control (:class:`ccmbrl.evaluation.StateNoiseController`; measured: zero-mean noise averages out,
so this is no bound for a code whose error is a fixed function of the state). One row per R² level, applied to the
variables ``--dims`` names (default: the pole's θ and θ̇; the cart's x and ẋ stay exact, as the
pixel codes read them at 0.9–1.0).

python benchmarks/experiments/cartpole_state_noise.py --r2 1,0.99,0.95,0.9,0.8,0.7 [--dims 2,3]
"""

import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelCartPole-v1"),
    data=xp.DataSpec(n=2_000, seed=1),  # the pixel probes' held-out set
    model=xp.ModelSpec(xp.ORACLE),
    planner=xp.PlannerSpec("icem", horizon=50),
    protocol=xp.ProtocolSpec("cartpole"),
)

parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--r2", default="1,0.99,0.95,0.9,0.8,0.7", help="comma-separated R² levels")
parser.add_argument("--dims", default="2,3", help="state variables made noisy (default θ, θ̇)")
torch.set_num_threads(1)
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
states = np.asarray(xp.make_dataset(spec, env).state, dtype=np.float64)
sigma = states.std(0)
dims = [int(d) for d in args.dims.split(",")]
print("state spread σ", np.round(sigma, 3).tolist(), "noisy variables", dims, flush=True)
for rho in (float(r) for r in args.r2.split(",")):
    std = np.zeros_like(sigma)
    std[dims] = sigma[dims] * np.sqrt(max(0.0, 1.0 - rho))
    controller = ev.StateNoiseController(xp.make_controller(spec, None, env), std, seed=spec.seed)
    r = xp.evaluate(spec, controller, env)
    print(
        f"R² {rho:g} noise std {np.round(std, 3).tolist()} time in goal "
        f"{r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}",
        flush=True,
    )
