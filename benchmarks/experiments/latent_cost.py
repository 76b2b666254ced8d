"""A saved pixel model on the pendulum swing-up protocol under a latent quadratic cost with
per-dimension weights: how much the planner's weighting of the latent decides control.

OMP_NUM_THREADS=1 python benchmarks/experiments/latent_cost.py MODEL.pt --q 1,1,0.1 --horizon 20
"""

import argparse

import gymnasium as gym
import numpy as np
import torch

from ccmbrl import evaluation as ev
from ccmbrl.models import WorldModel
from ccmbrl.planning import QuadraticCost, make_planner
from ccmbrl.tasks import get_task

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("model", help="a saved world model (WorldModel.save)")
parser.add_argument("--q", default="1", help="latent weights: one number, or one per dimension")
parser.add_argument("--r", type=float, default=0.01, help="action weight")
parser.add_argument("--horizon", type=int, default=20, help="iCEM horizon")
parser.add_argument("--dt", type=float, default=0.1, help="the env's time step")
parser.add_argument("--starts", type=int, default=10, help="start states")
parser.add_argument("--steps", type=int, default=50, help="steps per start")
args = parser.parse_args()
torch.set_num_threads(1)
model = WorldModel.load(args.model).eval()
env = gym.make("ccmbrl/PixelPendulum-v1", dt=args.dt)
protocol = ev.get_protocol("pendulum-swingup")
latent_fn = ev.encoder_latent_fn(model)
z_goal = ev.goal_latent(env, get_task(protocol.base_id).goal(), latent_fn)
q = torch.tensor([float(x) for x in args.q.split(",")])
cost = QuadraticCost(z_goal, Q=q if len(q) > 1 else q[0], R=args.r)
planner = make_planner("icem", horizon=args.horizon, seed=0)
controller = ev.LatentMPC(model, planner, cost, env.action_space, latent_fn=latent_fn)
r = ev.evaluate_controller(
    controller, env, protocol, n_starts=args.starts, steps=args.steps, seed=0
)
print(f"Q {args.q} H {args.horizon}: time in goal {r['time_in_goal']:.3f} "
      f"± {np.std(r['time_in_goal_per_start']):.2f}")  # fmt: skip
