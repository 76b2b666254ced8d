"""Reference line for the pendulum β sweep: the original-space cost of applying no torque at all.

The sweep's MPC cost Σ θ² + θ̇² + 0.01 u² (``pendulum-hanging`` protocol) is compared against this
to tell "controls better" from "does less": a controller that leaves the pendulum hanging scores
close to this number. It runs through the same evaluator as the sweep, with the zero-action
controller in place of MPC.

    python examples/zero_action_reference.py [--seeds 3] [--dt 0.1]
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import ccmbrl  # noqa: F401  (registers the ids)
from ccmbrl.evaluation import ZeroController, evaluate_controller


def zero_action_cost(seed: int, dt: float, protocol: str = "pendulum-hanging") -> float:
    """Mean original-space cost of u = 0 over the protocol's start states for ``seed``.

    :param seed: seed of the start states (the sweep uses the model's seed)
    :param dt: pendulum time step
    :param protocol: evaluation protocol name
    :return: mean cost over start states
    """
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=dt)
    try:
        result = evaluate_controller(ZeroController(env.action_space), env, protocol, seed=seed)
    finally:
        env.close()
    return result["mpc_cost"]


def main() -> None:
    """Print the zero-torque cost per seed and its mean."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--dt", type=float, default=0.1)
    args = parser.parse_args()
    per_seed = [zero_action_cost(s, args.dt) for s in range(args.seeds)]
    for s, c in enumerate(per_seed):
        print(f"seed {s}: zero-torque cost {c:.1f}")
    print(f"mean over seeds: {np.mean(per_seed):.1f}")


if __name__ == "__main__":
    main()
