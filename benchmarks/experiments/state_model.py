# learned MLP on true pendulum state (dt 0.1) + MPPI/iCEM on reward objective vs quadratic
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.data import TransitionDataset, collect
from ccmbrl.models import MLP
from ccmbrl.planning import QuadraticCost, RewardObjective, make_planner
from ccmbrl.training import fit

torch.set_num_threads(1)
env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
ds = collect(env, 15000, seed=0)
feat = lambda s: np.stack([np.cos(s[:, 0]), np.sin(s[:, 0]), s[:, 1]], -1).astype(np.float32)
st = TransitionDataset.from_tensors(
    obs=torch.tensor(feat(ds.state.numpy())),
    next_obs=torch.tensor(feat(ds.next_state.numpy())),
    action=ds.action,
    reward=ds.reward,
    terminated=ds.terminated,
    observation_space=gym.spaces.Box(-8, 8, (3,)),
    action_space=env.action_space,
)
import os

torch.manual_seed(0)
model = MLP(
    (3,),
    1,
    ensemble=int(sys.argv[1]),
    hidden=int(os.environ.get("HID", 200)),
    activation=os.environ.get("ACT", "silu"),
)
t = time.perf_counter()
h = fit(
    model,
    st,
    epochs=int(sys.argv[2]),
    batch_size=int(os.environ.get("BS", 256)),
    lr=float(os.environ.get("LR", 1e-3)),
    seed=0,
)
print("fit", time.perf_counter() - t, "s", {k: round(v, 5) for k, v in h[-1].items() if "mse" in k})
model.eval()
prot = ev.get_protocol("pendulum-swingup")
lf = lambda obs, info: torch.as_tensor(feat(np.asarray(info["state"])[None]))
obj = RewardObjective(model)
qc = QuadraticCost(
    torch.tensor([1.0, 0.0, 0.0]), Q=torch.diag(torch.tensor([1.0, 1.0, 0.1])) * 50, R=1.0
)
for spec in sys.argv[3:]:
    name, objn, *kv = spec.split(",")
    kw = {k: (float(v) if "." in v else int(v)) for k, v in (x.split("=") for x in kv)}
    pl = make_planner(name, seed=0, **kw)
    t = time.perf_counter()
    r = ev.evaluate_control(
        model, env, pl, prot, latent_fn=lf, cost=obj if objn == "ret" else qc, steps=50, n_starts=10
    )
    print(
        f"{spec:50s} tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  {(time.perf_counter() - t) / 0.5:.1f} ms/step",
        flush=True,
    )
