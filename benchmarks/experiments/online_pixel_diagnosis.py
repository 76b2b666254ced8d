"""Why the online pixel agent fails: learn, save the model, probe its latent, run the swing-up
protocol, then refit only its inner dynamics on uniform-state data and run it again.

RDE=100 python benchmarks/experiments/online_pixel_diagnosis.py 5000 [out.pt]

``RDE`` sets the refits' ``refit_dynamics_epochs`` for the run (a FrameAE subclass with that
recipe: the library's defaults stay as they are for every other caller).
"""

import os
import sys
import time

import gymnasium as gym
import torch
from stable_baselines3.common.evaluation import evaluate_policy

from ccmbrl import evaluation as ev
from ccmbrl.agents import MPCAgent
from ccmbrl.data import collect
from ccmbrl.models import FrameAE
from ccmbrl.planning import RewardObjective, make_planner

torch.set_num_threads(1)
model_class = FrameAE
if os.environ.get("RDE"):

    class model_class(FrameAE):  # noqa: N801  (the same model with another refit recipe)
        train_defaults = {**FrameAE.train_defaults, "refit_dynamics_epochs": int(os.environ["RDE"])}


steps = int(sys.argv[1])
out = sys.argv[2] if len(sys.argv) > 2 else "online_pixel_model.pt"
env_id = "ccmbrl/PixelPendulum-v1"  # Gymnasium's dt = 0.05: the protocol runs 100 steps, H = 40


def swingup(model):
    planner = make_planner("icem", horizon=40, seed=0)
    r = ev.evaluate_control(
        model, env, planner, "pendulum-swingup", cost=RewardObjective(model), steps=100
    )
    return r["time_in_goal"]


agent = MPCAgent(model_class, env=env_id, seed=0)
t = time.perf_counter()
agent.learn(steps)
print(
    f"learn {time.perf_counter() - t:.0f} s; training returns",
    [round(e["r"]) for e in agent.ep_info_buffer],
)
model = agent.world_model
model.save(out)
env = gym.make(env_id)
probe = ev.probe_r2(model, collect(env, 2000, seed=1), quadratic=True)
print("probe", {k: round(v, 3) for k, v in probe.items()})
eval_env = gym.make(env_id)
eval_env.reset(seed=123)
mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=5, deterministic=True)
print(f"online agent: return {mean:.1f} ± {std:.1f} (5 episodes)")
print(f"swing-up protocol, the online model: time in goal {swingup(model):.3f}")
model.fit_dynamics(collect(env, 15_000, seed=0), epochs=60, seed=0)
model.eval()
print(f"swing-up protocol, inner dynamics refit on 15,000 uniform: {swingup(model):.3f}")
