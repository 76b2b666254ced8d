"""Does a saved cart-pole pixel model know what a push does to the pole? The decision-level
diagnosis of a code that holds the pole's angle but does not balance it.

From seeded starts near upright (one random step first, so the frames show the start's
velocity), the pole's angle ``k`` steps later under "always left" and "always right" is read
twice: from the real env, and from the model's latent rollout mapped to θ by a probe (least
squares with quadratic features, fitted on held-out codes). Printed: the probe's R² on θ now,
the rollout's R² on θ_k, and how well the predicted effect of the push, θ_k(right) − θ_k(left),
matches the real one (sign agreement, RMS error).

python benchmarks/experiments/cartpole_action_effect.py model.pt --k 5
"""

import argparse
import json

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import experiment as xp
from ccmbrl.envs import reset_to_state
from ccmbrl.evaluation import probe_features
from ccmbrl.models import WorldModel
from ccmbrl.planning.model_env import LatentModelEnv

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("model", help="a saved cart-pole pixel model")
parser.add_argument("--k", type=int, default=5, help="steps of constant push")
parser.add_argument("--starts", type=int, default=100, help="start states")
parser.add_argument("--env-kwargs", type=json.loads, default={},
                    help='the pixel env\'s keyword arguments, e.g. \'{"frames": 5}\'')  # fmt: skip
parser.add_argument("--seed", type=int, default=0, help="seed of the starts")
args = parser.parse_args()
torch.set_num_threads(1)
model = WorldModel.load(args.model).eval()
spec = xp.ExperimentSpec(env=xp.EnvSpec("ccmbrl/PixelCartPole-v1", kwargs=args.env_kwargs))
env = gym.make(spec.env.id, **spec.env.kwargs)
held = xp.make_dataset(spec.override("data.n=2000", "data.seed=1"), env)


with torch.no_grad():
    zh = model.encode(torch.as_tensor(held.obs)).mean.double().numpy()
theta_h = np.asarray(held.state)[:, 2]
half = len(zh) // 2
coef, *_ = np.linalg.lstsq(probe_features(zh[:half]), theta_h[:half], rcond=None)


def r2(pred: np.ndarray, true: np.ndarray) -> float:
    return float(1 - ((pred - true) ** 2).mean() / true.var())


print(
    f"probe R² of θ on held-out codes: {r2(probe_features(zh[half:]) @ coef, theta_h[half:]):.3f}"
)
rng = np.random.default_rng(args.seed)
latent_env = LatentModelEnv(model, env.action_space)


def latent(obs: np.ndarray, before: int) -> torch.Tensor:
    """The latent of one observation after action ``before`` (a model whose latent carries the
    previous action reads it, ``model.update``; any other encodes the frames alone)."""
    prev = latent_env.to_model(np.array([before]))
    with torch.no_grad():
        return model.update(model.init_belief(1), torch.as_tensor(obs)[None], prev)


pred, true = {0: [], 1: []}, {0: [], 1: []}
z_pred, z_true = {0: [], 1: []}, {0: [], 1: []}
for i in range(args.starts):
    start = np.array([rng.uniform(-1, 1), rng.uniform(-0.5, 0.5), rng.uniform(-0.15, 0.15),
                      rng.uniform(-0.5, 0.5)])  # fmt: skip
    first = int(rng.integers(2))
    for push in (0, 1):
        reset_to_state(env, start, seed=args.seed + i)
        obs, *_ = env.step(first)
        z0 = latent(obs, first)
        for _ in range(args.k):
            obs, *_, info = env.step(push)  # past 12° too: the effect, not the episode
        true[push].append(info["state"][2])
        z_true[push].append(latent(obs, push)[0])
        with torch.no_grad():
            a = latent_env.to_model(np.full(args.k, push))
            zk = latent_env.rollout(z0, a[None, None])[0, 0, -1]
        pred[push].append(float((probe_features(zk[None].double().numpy()) @ coef)[0]))
        z_pred[push].append(zk)
P = {p: np.array(v) for p, v in pred.items()}
T = {p: np.array(v) for p, v in true.items()}
dp, dt = P[1] - P[0], T[1] - T[0]
print(f"θ_{args.k} from the rollout: R² {r2(P[0], T[0]):.3f} (left), {r2(P[1], T[1]):.3f} (right)")
# the real effect is nearly the same from every start (the push's lever on the pole), so the
# question is whether the model predicts its size and sign from each start
print(
    f"effect of the push θ_{args.k}(right) − θ_{args.k}(left): real {dt.mean():+.3f} ± "
    f"{dt.std():.3f} rad, predicted {dp.mean():+.3f} ± {dp.std():.3f}; same sign "
    f"{np.mean(np.sign(dp) == np.sign(dt)):.2f}, RMS error {np.sqrt(((dp - dt) ** 2).mean()):.3f}"
)
# the same in the latent itself, without the probe: the push's effect on the encoded frames
# against the rollout's
# (the frames' part only: a latent that carries the previous action holds the push there too)
n = getattr(model, "frame_latent_dim", model.latent_dim)
real = (torch.stack(z_true[1]) - torch.stack(z_true[0]))[:, :n]
said = (torch.stack(z_pred[1]) - torch.stack(z_pred[0]))[:, :n]
cos = torch.nn.functional.cosine_similarity(said, real, dim=-1)
ratio = said.norm(dim=-1) / real.norm(dim=-1).clamp(min=1e-12)
print(
    f"latent effect of the push: cosine (rollout vs encoded) median {cos.median():.3f}, "
    f"norm ratio median {ratio.median():.3f}"
)
