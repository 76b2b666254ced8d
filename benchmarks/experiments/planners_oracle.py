"""Planners on the StateOracle, PCC swing-up (10 starts, 5 s episodes): the true reward
(``protocol.objective=return``, the default) or the oracle's quadratic cost
(``protocol.objective=quadratic``); ``env.kwargs.dt`` sets the time step (default 0.1). One row
per ``--variant`` (a planner setting over the spec's iCEM at horizon 30):

python benchmarks/experiments/planners_oracle.py protocol.objective=quadratic \
    --variant '{"planner.horizon": 30}' \
    --variant '{"planner.name": "cem", "planner.horizon": 30, "planner.kwargs.noise_beta": 2.0}'
"""

import json

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    model=xp.ModelSpec(xp.ORACLE),
    planner=xp.PlannerSpec("icem", horizon=30),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
spec, args = xp.spec_from_argv(parser)
dt = spec.env.kwargs["dt"]
# 5 s episodes at this time step, unless the command line sets them
spec = spec.replace(protocol={"steps": spec.protocol.steps or int(round(5.0 / dt))})
env = xp.make_env(spec)
labels = args.variant or [json.dumps(spec.planner.to_dict())]
for label, row in zip(labels, xp.variants_from_args(args, spec), strict=True):
    r = xp.score(row, xp.build_model(row, env), env)
    print(
        f"dt {dt} {row.protocol.objective} {label:50s} tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  {r['ms_per_action']:.1f} ms/step",
        flush=True,
    )
