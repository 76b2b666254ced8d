# FrameAE on 15k uniform pendulum transitions at dt 0.1: probe R², then swing-up time-in-goal
import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import FrameAE
from ccmbrl.planning import RewardObjective, make_planner
from ccmbrl.training import fit

torch.set_num_threads(int(os.environ.get("THREADS", 2)))
kw = json.loads(sys.argv[1])
E1 = int(sys.argv[2])
E2 = int(sys.argv[3])
seed = int(os.environ.get("SEED", 0))
env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
ds = collect(env, 15000, seed=seed)
test = collect(env, 2000, seed=seed + 100)
torch.manual_seed(seed)
model = FrameAE.for_env(env, **kw)
t = time.perf_counter()
h = fit(
    model,
    ds,
    epochs=E1,
    batch_size=int(os.environ.get("BS", 128)),
    lr=float(os.environ.get("LR", 1e-3)),
    seed=seed,
)
t1 = time.perf_counter() - t
print(
    "fit",
    round(t1),
    "s",
    {k: round(v, 4) for k, v in h[-1].items() if k.startswith("train/") and "grad" not in k},
)
if E2:
    h2 = model.fit_dynamics(ds, epochs=E2, seed=seed)
    print(
        "fit_dynamics",
        round(time.perf_counter() - t - t1),
        "s",
        {k: round(v, 5) for k, v in h2[-1].items() if "mse" in k},
    )
model.eval()


# held-out probe R²
def r2(model, d):
    with torch.no_grad():
        z = (
            torch.cat([model.encode(d.obs[i : i + 1000]).mean for i in range(0, len(d), 1000)])
            .double()
            .numpy()
        )
    Y = ev.state_features(d.state.numpy(), "Pendulum-v1")
    n = len(z) // 2
    X = np.concatenate([z, np.ones((len(z), 1))], 1)
    w, *_ = np.linalg.lstsq(X[:n], Y[:n], rcond=None)
    res = Y[n:] - X[n:] @ w
    return 1 - res.var(0) / Y[n:].var(0)


print("probe R2 (cos, sin, thdot):", np.round(r2(model, test), 3))


def r2q(model, d):
    with torch.no_grad():
        z = (
            torch.cat([model.encode(d.obs[i : i + 1000]).mean for i in range(0, len(d), 1000)])
            .double()
            .numpy()
        )
    q = np.concatenate([z, (z[:, :, None] * z[:, None, :]).reshape(len(z), -1)], 1)
    Y = ev.state_features(d.state.numpy(), "Pendulum-v1")
    n = len(z) // 2
    X = np.concatenate([q, np.ones((len(z), 1))], 1)
    w, *_ = np.linalg.lstsq(X[:n], Y[:n], rcond=None)
    return 1 - (Y[n:] - X[n:] @ w).var(0) / Y[n:].var(0)


print("quadratic probe R2:", np.round(r2q(model, test), 3))
with torch.no_grad():
    e = model.encode_frames(test.obs[:, -1]).numpy()
ang = np.arctan2(e[:, 1], e[:, 0])
th = test.state.numpy()[:, 0]
# circular correlation with either orientation
for sgn in (1, -1):
    d = np.angle(np.exp(1j * (ang - sgn * th)))
    print(
        f"orientation {sgn}: circular spread of (code angle - θ) = {np.abs(np.exp(1j * d).mean()):.3f} (1 = perfect)"
    )
prot = ev.get_protocol("pendulum-swingup")
obj = RewardObjective(model)
for spec in sys.argv[4:]:
    name, *kv = spec.split(",")
    pkw = {k: (float(v) if "." in v else int(v)) for k, v in (x.split("=") for x in kv)}
    pl = make_planner(name, seed=0, **pkw)
    t = time.perf_counter()
    r = ev.evaluate_control(model, env, pl, prot, cost=obj, steps=50, n_starts=10)
    print(
        f"{spec:45s} tig {r['time_in_goal']:.3f} ± {np.std(r['time_in_goal_per_start']):.2f}  {(time.perf_counter() - t) / 0.5:.1f} ms/step",
        flush=True,
    )
if os.environ.get("SAVE"):
    model.save(os.environ["SAVE"])
