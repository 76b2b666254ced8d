"""FrameAE with its recipe (``train_model``) on N uniform pixel-pendulum transitions at time step
DT, then the swing-up protocol at that step (2 s horizon, 5 s episodes, 10 starts).

python benchmarks/experiments/pixel_swingup_dt.py env.kwargs.dt=DT data.n=N ['model.kwargs={"velocity": "difference"}']

Measured: the angle vs chord-difference velocity offline (docs/why-control.md, "What did not help").
"""

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    data=xp.DataSpec(n=15_000, held_out=2_000),
    model=xp.ModelSpec("FrameAE"),
    planner=xp.PlannerSpec("icem"),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10),
    probe=True,
)

torch.set_num_threads(1)
spec, _ = xp.spec_from_argv(xp.spec_parser(SPEC, __doc__))
dt = spec.env.kwargs["dt"]
# 2 s of look-ahead and 5 s episodes at this time step, unless the command line sets them
spec = spec.replace(
    planner={"horizon": spec.planner.horizon or int(round(2.0 / dt))},
    protocol={"steps": spec.protocol.steps or int(round(5.0 / dt))},
)
r = xp.run(spec).rows[0]
print(f"train {r['train_s']:.0f} s", flush=True)
print({k: round(v, 3) for k, v in r["probe_r2"].items()}, flush=True)
spread = np.std(r["time_in_goal_per_start"])
print(
    f"dt {dt} n {spec.data.n} {spec.model.kwargs}: time in goal {r['time_in_goal']:.3f} ± "
    f"{spread:.2f}, return {r['return']:.1f}"
)
