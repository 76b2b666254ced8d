"""MPCAgent with its defaults on a Gymnasium env, then SB3's evaluate_policy.

python benchmarks/experiments/online_agent.py CartPole-v1 5000 ['{"json": "kwargs"}'] [--seed 0] [--episodes 10] [--save agent.zip]

The last line printed is a JSON object: ``{"seed", "returns", "learn_s", "eval_s"}``.
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("env_id", help="a Gymnasium id, e.g. CartPole-v1 or ccmbrl/PixelPendulum-v1")
parser.add_argument("steps", type=int, help="env steps of agent.learn")
parser.add_argument("kwargs", nargs="?", type=json.loads, default={},
                    help='MPCAgent arguments as a JSON object, e.g. \'{"exploration_beta": 0}\'')  # fmt: skip
parser.add_argument("--seed", type=int, default=0, help="the agent's seed")
parser.add_argument("--episodes", type=int, default=10, help="evaluate_policy episodes")
parser.add_argument(
    "--save",
    default=None,
    help="also save the trained agent to this zip (its replay buffer beside it, <name>_buffer)",
)
args = parser.parse_args()
env_id, steps, kw, seed = args.env_id, args.steps, args.kwargs, args.seed
torch.set_num_threads(1)
t = time.perf_counter()
agent = MPCAgent("auto", env_id, seed=seed, **{"verbose": 0, **kw})  # kw may set verbose
print("horizon", agent.horizon, "planner", agent.planner, agent.policy.planner)
agent.learn(steps)
tl = time.perf_counter() - t
if args.save:
    agent.save(args.save)
    agent.save_replay_buffer(args.save.removesuffix(".zip") + "_buffer")
ev_env = Monitor(gym.make(env_id))  # evaluate_policy reads the episodes from the Monitor
ev_env.reset(seed=123)
t = time.perf_counter()
returns, _ = evaluate_policy(
    agent, ev_env, n_eval_episodes=args.episodes, deterministic=True, return_episode_rewards=True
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
