"""MPCAgent with its defaults on a Gymnasium env, then SB3's evaluate_policy.

python benchmarks/experiments/online_agent.py CartPole-v1 5000 ['{"json": "kwargs"}'] [--seed 0] [--episodes 10] [--save agent.zip] [--oracle]

The evaluation starts are the env's resets after ``reset(seed=123)``. ``--oracle`` trains
nothing: on a ccmbrl pixel env it plans the true dynamics and reward (``StateOracle``) with the
agent's planner, horizon and seed from the same starts (their true states), the reference a
learned model is read against.

The last line printed is a JSON object: ``{"seed", "returns", "learn_s", "eval_s"}``.
"""

import argparse
import copy
import json
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.evaluation import oracle_controller, run_episode

EVAL_SEED = 123  # the evaluation's starts: the env's resets after reset(seed=EVAL_SEED)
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
parser.add_argument("--oracle", action="store_true",
                    help="plan the true dynamics and reward from the same starts instead (no training)")  # fmt: skip
args = parser.parse_args()
env_id, steps, kw, seed = args.env_id, args.steps, args.kwargs, args.seed
torch.set_num_threads(1)
t = time.perf_counter()
agent = MPCAgent("auto", env_id, seed=seed, **{"verbose": 0, **kw})  # kw may set verbose
print("horizon", agent.horizon, "planner", agent.planner, agent.policy.planner)
if args.oracle:
    starts_env = gym.make(env_id)
    starts_env.reset(seed=EVAL_SEED)
    starts = [starts_env.reset()[1]["state"] for _ in range(args.episodes)]
    env = gym.make(env_id)
    # the agent's own planner (its horizon, budget and seed), on the true dynamics and reward
    oracle = oracle_controller(env, None, copy.deepcopy(agent.policy.planner), objective="return")
    t = time.perf_counter()
    steps_each = env.spec.max_episode_steps
    returns = [sum(run_episode(oracle, env, s, steps_each, seed=i).rewards) for i, s in enumerate(starts)]  # fmt: skip
    te = time.perf_counter() - t
    print(f"{env_id} oracle seed {seed}: return {np.mean(returns):.1f} ± {np.std(returns):.1f}; "
          f"{[round(r) for r in returns]}; eval {te:.0f} s")  # fmt: skip
    print(json.dumps({"seed": seed, "returns": [float(r) for r in returns], "learn_s": 0.0, "eval_s": te}))  # fmt: skip
    raise SystemExit
agent.learn(steps)
tl = time.perf_counter() - t
if args.save:
    agent.save(args.save)
    agent.save_replay_buffer(args.save.removesuffix(".zip") + "_buffer")
ev_env = Monitor(gym.make(env_id))  # evaluate_policy reads the episodes from the Monitor
ev_env.reset(seed=EVAL_SEED)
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
