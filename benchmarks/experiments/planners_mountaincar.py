"""iCEM on MountainCarContinuous-v0's true dynamics (written out in torch) and its known reward.

Checks that the task's planning facts (80-step horizon, ``Task.reward_fn``) can reach the flag
before any model is learned; prints (return, steps) of 3 episodes per planner spec, each a JSON
``ccmbrl.experiment.PlannerSpec`` (name iCEM, seed 0 and the task's horizon unless it sets them):

python benchmarks/experiments/planners_mountaincar.py '{"horizon": 80}' '{"horizon": 30}'
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

from ccmbrl.experiment import PlannerSpec
from ccmbrl.planning import RewardObjective, make_planner, resolve_horizon
from ccmbrl.tasks import get_task

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("planners", nargs="+", metavar="JSON",
                    help='a planner spec per row, e.g. \'{"horizon": 80, "kwargs": '
                         '{"num_samples": 500}}\'')  # fmt: skip
args = parser.parse_args()
try:
    specs = [PlannerSpec.from_json(text) for text in args.planners]
except ValueError as err:
    parser.error(str(err))
torch.set_num_threads(1)
task = get_task("MountainCarContinuous-v0")


class TrueMountainCar:
    """Gymnasium's MountainCarContinuous-v0 step, batched (power 0.0015, gravity 0.0025)."""

    has_reward, action_dim, latent_dim = True, 1, 2

    def transition(self, z, a):
        x, v = z[..., 0], z[..., 1]
        v = (v + 0.0015 * a[..., 0].clamp(-1, 1) - 0.0025 * torch.cos(3 * x)).clamp(-0.07, 0.07)
        x = (x + v).clamp(-1.2, 0.6)
        v = torch.where((x <= -1.2) & (v < 0), torch.zeros_like(v), v)
        return torch.stack([x, v], -1)

    def reward(self, z, a, z_next):
        return task.reward_fn(z, a, z_next)

    def continuation(self, z, a, z_next):
        return 1.0 - task.termination_fn(z, a, z_next).float()


model = TrueMountainCar()
env = gym.make("MountainCarContinuous-v0")
for text, spec in zip(args.planners, specs, strict=True):
    planner = make_planner(spec.name, horizon=resolve_horizon(task, spec.horizon),
                           seed=0 if spec.seed is None else spec.seed, **spec.kwargs)  # fmt: skip
    episodes, n, t = [], 0, time.perf_counter()
    for ep in range(3):
        obs, _ = env.reset(seed=ep)
        planner.reset()
        ret, steps = 0.0, 0
        for _ in range(300):
            a = planner.plan(
                model, torch.as_tensor(obs)[None], RewardObjective(model), env.action_space
            )
            obs, r, terminated, _, _ = env.step(np.asarray(a).reshape(1))
            ret, n, steps = ret + r, n + 1, steps + 1
            if terminated:
                break
        episodes.append((round(ret, 1), steps))
    print(text, episodes, f"{1000 * (time.perf_counter() - t) / n:.0f} ms/step", flush=True)
