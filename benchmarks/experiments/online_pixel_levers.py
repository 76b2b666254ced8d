"""Where a trained online pixel agent loses return: the planner, the horizon, or the dynamics fit.

python benchmarks/experiments/online_pixel_levers.py AGENT.zip [--env ID] [--episodes 10]
    [--variants base,budget,horizon,dyn,ens,warm] [--dyn-epochs 300]

Loads an agent saved by ``online_agent.py --save AGENT.zip`` (its replay buffer beside it,
``AGENT_buffer``) and evaluates the same weights under each variant with SB3's
``evaluate_policy`` from the same starts as ``online_agent.py`` (eval env reset with seed 123):

- ``base``: as trained (reproduces ``online_agent.py``'s figure);
- ``budget``: the planner at twice the samples and iterations;
- ``horizon``: 1.5× the planning horizon;
- ``dyn``: the inner latent dynamics refitted from a fresh initialisation on the replay buffer's
  codes (the encoder unchanged), ``--dyn-epochs`` epochs (``fit_dynamics(reinit=True)``);
- ``ens``: the same with a 5-member ensemble;
- ``warm``: the inner latent dynamics as trained, fitted ``--dyn-epochs`` more epochs.

Prints one line per variant and a final JSON object ``{variant: returns}``.
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.evaluation import evaluate_policy

import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)
from ccmbrl.agents import MPCAgent
from ccmbrl.recipes import fit_dynamics

VARIANTS = ("base", "budget", "horizon", "dyn", "ens", "warm")
parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("agent", help="a zip written by online_agent.py --save")
parser.add_argument("--env", default="ccmbrl/PixelPendulum-v1", help="the agent's env id")
parser.add_argument("--episodes", type=int, default=10, help="evaluate_policy episodes")
parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, in order")
parser.add_argument("--dyn-epochs", type=int, default=300, help="epochs of dyn, ens and warm")
parser.add_argument("--fit-seed", type=int, default=None,
                    help="seed of the dyn / ens / warm fit (default: the agent's seed)")  # fmt: skip
args = parser.parse_args()
torch.set_num_threads(1)
env_id = args.env
unknown = set(args.variants.split(",")) - set(VARIANTS)
if unknown:
    parser.error(f"--variants {sorted(unknown)} unknown: choose from {','.join(VARIANTS)}")


def evaluate(agent):
    ev_env = gym.make(env_id)
    ev_env.reset(seed=123)
    returns, _ = evaluate_policy(
        agent,
        ev_env,
        n_eval_episodes=args.episodes,
        deterministic=True,
        return_episode_rewards=True,
    )
    return [float(r) for r in returns]


def refit_dynamics(agent, members, fresh=True):
    agent.load_replay_buffer(args.agent.removesuffix(".zip") + "_buffer")
    model = agent.policy.world_model
    seed = agent.seed if args.fit_seed is None else args.fit_seed
    if members > 1:  # fit_dynamics(reinit=True) rebuilds the model's own inner MLP, one member
        torch.manual_seed(seed or 0)
        model.dynamics = model.new_dynamics(ensemble=members)
    r = model.train_defaults
    history = fit_dynamics(
        model,
        agent.buffer_dataset(),
        epochs=args.dyn_epochs,
        batch_size=r["dynamics_batch_size"],
        lr=r["dynamics_lr"],
        seed=seed,
        reinit=fresh and members == 1,
    )
    print(
        f"  dynamics loss: first epoch {history[0]['train/loss']:.4g}, last {history[-1]['train/loss']:.4g}"
    )


saved = MPCAgent.load(args.agent, env=gym.make(env_id))
overrides = {  # the variants that change the agent's arguments, not its weights
    "budget": {"planner_kwargs": {**saved.planner_kwargs, "num_samples": 600, "iterations": 6}},
    "horizon": {"horizon": int(round(1.5 * saved.policy.horizon))},
}
out = {}
for name in args.variants.split(","):
    t = time.perf_counter()
    agent = MPCAgent.load(args.agent, env=gym.make(env_id), **overrides.get(name, {}))
    if name in ("dyn", "ens", "warm"):
        refit_dynamics(agent, 5 if name == "ens" else 1, fresh=name != "warm")
    fit_s = time.perf_counter() - t
    returns = evaluate(agent)
    out[name] = returns
    print(
        f"{name}: {np.mean(returns):.1f} ± {np.std(returns):.1f} "
        f"({[round(r) for r in returns]}); prep {fit_s:.0f} s, total {time.perf_counter() - t:.0f} s",
        flush=True,
    )
print(json.dumps(out))
