"""FrameAE on the pixel cart-pole: a position-code variant, then the `cartpole` protocol.

python benchmarks/experiments/cartpole_pixels.py 'model.kwargs={"position_dim": 2}' model.epochs=10
"""

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelCartPole-v1"),
    data=xp.DataSpec(n=15_000, held_out=2_000),
    model=xp.ModelSpec("FrameAE"),
    planner=xp.PlannerSpec("icem", horizon=10),
    protocol=xp.ProtocolSpec("cartpole"),
    probe=True,
)

torch.set_num_threads(1)
spec, _ = xp.spec_from_argv(xp.spec_parser(SPEC, __doc__))
r = xp.run(spec).rows[0]
print(f"train {r['train_s']:.0f} s", flush=True)
print({k: round(v, 3) for k, v in r["probe_r2"].items()}, flush=True)
print(f"{spec.model.kwargs} time in goal {r['time_in_goal']:.3f} ± "
      f"{np.std(r['time_in_goal_per_start']):.2f}")  # fmt: skip
