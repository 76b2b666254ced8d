"""Refit a saved FrameAE's inner dynamics with other MLP arguments, then the swing-up protocol.

Each ``--dynamics`` is a JSON object of the inner ``MLP``'s arguments; each ``--variant`` a row of
planner settings scored for every one of them (ms/step includes the env and the encoder). A
FrameAE saved by ``pixel_model.py --save fae.pt`` is the input:

python benchmarks/experiments/pixel_dynamics.py --model fae.pt --dynamics '{"activation": "silu",
    "head_hidden": 128}' --dynamics '{"activation": "relu"}' [--variant '{"planner.kwargs":
    {"num_samples": 300}}']
"""

import copy
import json
import time

import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl.models import MLP, WorldModel

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    data=xp.DataSpec(n=15_000),
    model=xp.ModelSpec("FrameAE"),
    planner=xp.PlannerSpec("icem", horizon=20, seed=0),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10, steps=50),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--model", required=True, help="a saved FrameAE")
parser.add_argument("--dynamics", action="append", type=json.loads, default=[],
                    help="inner MLP arguments, as JSON (repeatable)")  # fmt: skip
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
ds = xp.make_dataset(spec, env)
base = WorldModel.load(args.model)
for dkw in args.dynamics or [{}]:
    m = copy.deepcopy(base)
    m.dynamics_kwargs = dkw
    torch.manual_seed(spec.seed)
    m.dynamics = MLP((2 * m.position_dim,), m.action_dim, **dkw)
    t = time.perf_counter()
    xp.refit_dynamics(spec, m, ds)
    fit_s = time.perf_counter() - t
    m.eval()
    for v in xp.variants_from_args(args, spec):
        r = xp.score(v, m, env)
        tig, sd = r["time_in_goal"], np.std(r["time_in_goal_per_start"])
        print(f"{dkw} {v.planner.kwargs}: tig {tig:.3f} ± {sd:.2f} "
              f"{r['ms_per_action']:.1f} ms/step [fit {fit_s:.0f} s]")  # fmt: skip
