"""Where a trained online pixel agent loses return: the planner, the horizon, or the dynamics fit.

python benchmarks/experiments/online_pixel_levers.py AGENT.zip [--env ID] [--episodes 10]
    [--variants base,budget,horizon,dyn,ens,warm] [--dyn-epochs 300] [--horizon H]
    [--fit-seeds 0,1,2] [--errors 10,40]

Loads an agent saved by ``online_agent.py --save AGENT.zip`` (its replay buffer beside it,
``AGENT_buffer``) and evaluates the same weights under each variant with SB3's
``evaluate_policy`` from the same starts as ``online_agent.py`` (eval env reset with seed 123):

- ``base``: as trained (reproduces ``online_agent.py``'s figure);
- ``budget``: the planner at twice the samples and iterations;
- ``horizon``: ``--horizon`` steps of planning horizon (default 1.5× the agent's);
- ``dyn``: the inner latent dynamics refitted from a fresh initialisation on the replay buffer's
  codes (the encoder unchanged), ``--dyn-epochs`` epochs (``fit_dynamics(reinit=True)``);
- ``ens``: the same with a 5-member ensemble;
- ``warm``: the inner latent dynamics as trained, fitted ``--dyn-epochs`` more epochs.

``--fit-seeds`` repeats the fresh fits ``dyn`` / ``ens`` once per fit seed (``dyn0``, ``dyn1``, ...;
``warm`` continues the trained weights with the agent's seed).
``--errors H1,H2`` also scores each variant's latent dynamics on the replay buffer's own episode
segments, ``H`` steps open loop (:func:`ccmbrl.evaluation.open_loop_errors`: ``latent``, the last
step's squared error in code variances, and ``return_mae``, the predicted against the recorded
sum of rewards), and prints the rank correlation over the variants between each error and the
return: can the buffer tell which fit will control?

Prints one line per variant and a final JSON object ``{variant: {"returns", errors...}}``.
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
from ccmbrl.evaluation import open_loop_errors
from ccmbrl.recipes import fit_dynamics

VARIANTS = ("base", "budget", "horizon", "dyn", "ens", "warm")
parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("agent", help="a zip written by online_agent.py --save")
parser.add_argument("--env", default="ccmbrl/PixelPendulum-v1", help="the agent's env id")
parser.add_argument("--episodes", type=int, default=10, help="evaluate_policy episodes")
parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated, in order")
parser.add_argument("--dyn-epochs", type=int, default=300, help="epochs of dyn, ens and warm")
parser.add_argument("--horizon", type=int, default=None,
                    help="the horizon variant's horizon (default: 1.5x the agent's)")  # fmt: skip
parser.add_argument("--fit-seeds", default=None,
                    help="comma-separated seeds of the dyn / ens fits, one variant each "
                         "(default: the agent's seed)")  # fmt: skip
parser.add_argument("--errors", default=None,
                    help="comma-separated open-loop horizons of the buffer errors (default: none)")  # fmt: skip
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


def refit_dynamics(agent, members, fresh, fit_seed):
    model = agent.policy.world_model
    seed = agent.seed if fit_seed is None else fit_seed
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


def spearman(x, y):  # errors and returns are continuous: no ties to rank
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


saved = MPCAgent.load(args.agent, env=gym.make(env_id))
overrides = {  # the variants that change the agent's arguments, not its weights
    "budget": {"planner_kwargs": {**saved.planner_kwargs, "num_samples": 600, "iterations": 6}},
    "horizon": {"horizon": args.horizon or int(round(1.5 * saved.policy.horizon))},
}
fit_seeds = [None] if args.fit_seeds is None else [int(x) for x in args.fit_seeds.split(",")]
horizons = [] if args.errors is None else [int(h) for h in args.errors.split(",")]
runs = []  # (label, variant, fit seed)
for name in args.variants.split(","):
    refits = name in ("dyn", "ens")
    for fs in fit_seeds if refits else [None]:
        runs.append((name if not refits or args.fit_seeds is None else f"{name}{fs}", name, fs))
out = {}
for label, name, fit_seed in runs:
    t = time.perf_counter()
    agent = MPCAgent.load(args.agent, env=gym.make(env_id), **overrides.get(name, {}))
    if name in ("dyn", "ens", "warm") or horizons:
        agent.load_replay_buffer(args.agent.removesuffix(".zip") + "_buffer")
    if name in ("dyn", "ens", "warm"):
        refit_dynamics(agent, 5 if name == "ens" else 1, name != "warm", fit_seed)
    fit_s = time.perf_counter() - t
    errors, data = {}, agent.buffer_dataset() if horizons else None
    for h in horizons:
        e = open_loop_errors(agent.policy.world_model, data, horizon=h)
        errors.update({f"latent@{h}": e["latent"], f"return_mae@{h}": e["return_mae"]})
    returns = evaluate(agent)
    out[label] = {"returns": returns, **errors}
    shown = "".join(f"; {k} {v:.4g}" for k, v in errors.items())
    print(
        f"{label}: {np.mean(returns):.1f} ± {np.std(returns):.1f} "
        f"({[round(r) for r in returns]}){shown}; prep {fit_s:.0f} s, "
        f"total {time.perf_counter() - t:.0f} s",
        flush=True,
    )
means = [float(np.mean(v["returns"])) for v in out.values()]
for key in [k for k in next(iter(out.values())) if "@" in k] if len(out) > 2 else []:
    rho = spearman([v[key] for v in out.values()], means)
    print(f"rank correlation of {key} with the return: {rho:+.2f} (negative: lower error, better)")
print(json.dumps(out))
