"""FrameAE on 15k uniform pendulum transitions at dt 0.1: probe R², the code's circular fit, then
swing-up time-in-goal for each ``--variant`` (planner settings).

OMP_NUM_THREADS=1 python benchmarks/experiments/pixel_model.py 'model.kwargs={"dynamics_kwargs":
    {"hidden": 128}}' model.epochs=15 model.dynamics_epochs=60 \
    --variant '{"planner.horizon": 20}' [--save fae.pt]
"""

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    data=xp.DataSpec(n=15_000, held_out=2_000),
    model=xp.ModelSpec("FrameAE"),
    planner=xp.PlannerSpec("icem"),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10, steps=50),
)

torch.set_num_threads(1)
parser = xp.spec_parser(SPEC, __doc__)
parser.add_argument("--save", help="save the trained model here (input of pixel_dynamics.py)")
spec, args = xp.spec_from_argv(parser)
env = xp.make_env(spec)
ds = xp.make_dataset(spec, env)
model = xp.build_model(spec, env)
history = xp.train(spec, model, ds)
model.eval()
print("train", {k: round(v, 5) for k, v in history[-1].items() if "mse" in k or "recon" in k})
test = xp.make_dataset(spec, env, split="held_out")
for kind, r2 in xp.probe(model, test).items():
    print(f"{kind} probe R²:", {k: round(v, 3) for k, v in r2.items()})
with torch.no_grad():
    e = model.encode_frames(test.obs[:, -1]).numpy()
ang, th = np.arctan2(e[:, 1], e[:, 0]), test.state.numpy()[:, 0]
for sgn in (1, -1):  # the code's angle against θ, either orientation
    d = np.angle(np.exp(1j * (ang - sgn * th)))
    print(f"orientation {sgn}: circular spread of (code angle - θ) = "
          f"{np.abs(np.exp(1j * d).mean()):.3f} (1 = perfect)")  # fmt: skip
for v in xp.variants_from_args(args, spec):
    r = xp.score(v, model, env)
    print(f"{v.planner.name} H={r['horizon']} {v.planner.kwargs}: tig {r['time_in_goal']:.3f} ± "
          f"{np.std(r['time_in_goal_per_start']):.2f}  {r['ms_per_action']:.1f} ms/step",
          flush=True)  # fmt: skip
if args.save:
    model.save(args.save)
