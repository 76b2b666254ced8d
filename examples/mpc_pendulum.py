"""MPCAgent on the pixel pendulum, exactly like an SB3 algorithm: learn, evaluate, save, load.

python examples/mpc_pendulum.py --timesteps 20000 --beta 0.5
tensorboard --logdir runs      # runs/MPC_1: rollout/*, train/*, controllability/*
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import ccmbrl  # noqa: F401  (registers ccmbrl/PixelPendulum-v1)
from ccmbrl.agents import MPCAgent


def main() -> None:
    """Train, evaluate, save and reload an MPCAgent on ``ccmbrl/PixelPendulum-v1``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--beta", type=float, default=0.5, help="controllability weight")
    parser.add_argument("--planner", default="cem", choices=["random", "cem", "mppi", "ilqr"])
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--log", default="runs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest here)")
    parser.add_argument("--save", default="mpc_pendulum", help="zip file (SB3 format)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    agent = MPCAgent(
        "E2C",
        "ccmbrl/PixelPendulum-v1",
        beta=args.beta,
        planner=args.planner,
        learning_starts=min(5_000, args.timesteps // 2),
        train_freq=2_500,
        n_epochs=10,
        tensorboard_log=args.log,
        seed=args.seed,
        verbose=1,
    )
    agent.learn(total_timesteps=args.timesteps, progress_bar=True)

    eval_env = Monitor(gym.make("ccmbrl/PixelPendulum-v1"))
    n = args.eval_episodes
    mean, std = evaluate_policy(agent, eval_env, n_eval_episodes=n, deterministic=True)
    print(f"evaluation return: {mean:.1f} ± {std:.1f} over {n} episodes")

    agent.save(args.save)  # SB3's zip layout, no pickles; the replay buffer is saved apart
    agent.save_replay_buffer(f"{args.save}_buffer")  # a TransitionDataset folder
    loaded = MPCAgent.load(args.save, env=eval_env)  # never unpickles: safe for others' files
    loaded.load_replay_buffer(f"{args.save}_buffer")  # learn(n, reset_num_timesteps=False) resumes
    obs, _ = eval_env.reset(seed=0)
    a1, _ = agent.predict(obs, episode_start=[True], deterministic=True)
    a2, _ = loaded.predict(obs, episode_start=[True], deterministic=True)
    print(f"saved to {args.save}.zip; same first action after loading: {a1} == {a2}")
    print(f"replay buffer: {len(loaded.replay_buffer)} transitions, in {args.save}_buffer/")


if __name__ == "__main__":
    main()
