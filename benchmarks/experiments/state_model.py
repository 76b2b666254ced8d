"""The MLP learned on the true pendulum state (dt 0.1), then iCEM / MPPI on the predicted return
or the protocol's latent quadratic cost, one ``--variant`` per row.

python benchmarks/experiments/state_model.py model.epochs=100 'model.kwargs={"hidden": 128}' \
    --variant '{"planner.horizon": 20}' \
    --variant '{"planner.name": "mppi", "protocol.objective": "quadratic"}'
"""

import numpy as np
import torch

from ccmbrl import experiment as xp

SPEC = xp.ExperimentSpec(
    env=xp.EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
    data=xp.DataSpec(n=15_000),
    model=xp.ModelSpec("MLP", {"hidden": 200}, observation="state", epochs=100, batch_size=256),
    planner=xp.PlannerSpec("icem"),
    protocol=xp.ProtocolSpec("pendulum-swingup", n_starts=10, steps=50),
)

torch.set_num_threads(1)
spec, args = xp.spec_from_argv(xp.spec_parser(SPEC, __doc__))
env = xp.make_env(spec)
ds = xp.model_dataset(spec, xp.make_dataset(spec, env), env)
model = xp.build_model(spec, env)
history = xp.train(spec, model, ds)
model.eval()
print("train", {k: round(v, 5) for k, v in history[-1].items() if "mse" in k})
for v in xp.variants_from_args(args, spec):
    r = xp.score(v, model, env)
    print(f"{v.planner.name} {v.protocol.objective} H={r['horizon']} {v.planner.kwargs}: "
          f"tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  "
          f"{r['ms_per_action']:.1f} ms/step", flush=True)  # fmt: skip
