"""MPCAgent with its defaults on a Gymnasium env, then SB3's evaluate_policy.

NEP=10 [SEED=0] python benchmarks/experiments/online_agent.py CartPole-v1 5000 ['{"json": "kwargs"}']
"""

import json
import os
import sys
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.evaluation import evaluate_policy

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent

torch.set_num_threads(1)
env_id, steps = sys.argv[1], int(sys.argv[2])
kw = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
t = time.perf_counter()
seed = int(os.environ.get("SEED", 0))
agent = MPCAgent("auto", env_id, seed=seed, verbose=0, **kw)
print("horizon", agent.horizon, "planner", agent.planner, agent.policy.planner)
agent.learn(steps)
tl = time.perf_counter() - t
ev_env = gym.make(env_id)
ev_env.reset(seed=123)
t = time.perf_counter()
n = int(os.environ.get("NEP", 10))
returns, _ = evaluate_policy(
    agent, ev_env, n_eval_episodes=n, deterministic=True, return_episode_rewards=True
)
te = time.perf_counter() - t
mean, std = float(np.mean(returns)), float(np.std(returns))
print("training returns", [round(e["r"]) for e in agent.ep_info_buffer])
print(
    f"{env_id} {steps} {kw} seed {seed}: return {mean:.1f} ± {std:.1f}; learn {tl:.0f} s, eval {te:.0f} s"
)
print(
    json.dumps({"seed": seed, "returns": [float(r) for r in returns], "learn_s": tl, "eval_s": te})
)
