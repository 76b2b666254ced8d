"""Train MPCAgent, PPO, SAC (DQN on cart-pole) (+ a state-based SB3 agent on pixels); compare.

    python examples/compare_with_sb3.py --timesteps 20000
    python examples/compare_with_sb3.py --env Pendulum-v1 --timesteps 6000 --algo-timesteps MPC=3000
    tensorboard --logdir runs      # the rollout/ep_rew_mean curves of every agent, overlaid

Prints a markdown table of evaluation returns (mean ± std over episodes) and, with ``--figure``,
draws the logged ``rollout/ep_rew_mean`` curves from the TensorBoard event files.
"""

from __future__ import annotations

import argparse
import json

import torch

from ccmbrl.compare import ALGOS, compare, parse_algo_timesteps, plot_runs


def main() -> None:
    """Parse the command line and run :func:`ccmbrl.compare.compare`."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--env",
        default="ccmbrl/PixelPendulum-v1",
        help="pixel env id, or a state env id (e.g. Pendulum-v1: MPC with an MLP model, MlpPolicy)",
    )
    parser.add_argument("--timesteps", type=int, default=20_000, help="env steps per agent")
    parser.add_argument("--algos", nargs="+", choices=ALGOS, default=None, help="default: per env")
    parser.add_argument(
        "--algo-timesteps",
        nargs="+",
        default=[],
        metavar="ALGO=STEPS",
        help="per-agent budgets overriding --timesteps, e.g. MPC=3000",
    )
    parser.add_argument("--log", default="runs", help="TensorBoard root shared by every agent")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument(
        "--eval-freq", type=int, default=None, help="also evaluate every N env steps (curves)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--planner-samples", type=int, default=None, help="MPC's CEM samples")
    parser.add_argument("--planner-iterations", type=int, default=None, help="MPC's CEM iterations")
    parser.add_argument(
        "--mpc-kwargs", type=json.loads, default=None, help="e.g. '{\"refit_growth\": 1.5}'"
    )
    parser.add_argument(
        "--sb3-kwargs", type=json.loads, default=None, help='e.g. \'{"SAC": {"batch_size": 64}}\''
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest here)")
    parser.add_argument("--json", default=None, help="also write the table as JSON to this file")
    parser.add_argument(
        "--figure",
        default=None,
        help="draw the ep_rew_mean curves (against steps and seconds) to this image",
    )
    parser.add_argument("--progress-bar", action="store_true")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    try:
        algo_timesteps = parse_algo_timesteps(args.algo_timesteps)
    except ValueError as err:
        parser.error(f"--algo-timesteps {err}")
    planner_kwargs = {}
    if args.planner_samples is not None:
        planner_kwargs["num_samples"] = args.planner_samples
        planner_kwargs["num_elites"] = max(2, args.planner_samples // 10)
    if args.planner_iterations is not None:
        planner_kwargs["iterations"] = args.planner_iterations
    mpc_kwargs = dict(args.mpc_kwargs or {})
    if planner_kwargs:  # on top of any planner_kwargs given in --mpc-kwargs
        mpc_kwargs["planner_kwargs"] = {**mpc_kwargs.get("planner_kwargs", {}), **planner_kwargs}
    result = compare(
        args.env,
        args.timesteps,
        algos=args.algos,
        algo_timesteps=algo_timesteps or None,
        tensorboard_log=args.log,
        seed=args.seed,
        n_eval_episodes=args.eval_episodes,
        eval_freq=args.eval_freq,
        mpc_kwargs=mpc_kwargs or None,
        sb3_kwargs=args.sb3_kwargs,
        progress_bar=args.progress_bar,
    )
    if args.json:
        result.save(args.json)
    if args.figure:
        runs = [r["run_dir"].rstrip("/").split("/")[-1] for r in result.rows]
        plot_runs(
            args.log,
            args.figure,
            runs=runs,
            x=("steps", "seconds"),
            title=f"{args.env}: rollout/ep_rew_mean (TensorBoard event files)",
        )


if __name__ == "__main__":
    main()
