"""How :func:`ccmbrl.compare.compare` builds each contender: the agent and its training env, with
budget-aware defaults (PPO's rollout sizes, replay buffer sizes, MPC's refit schedule)."""

from __future__ import annotations

import inspect
from typing import Any

from stable_baselines3 import DQN, PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.preprocessing import is_image_space

from ccmbrl.agents import MPCAgent

_SB3 = {"PPO": PPO, "SAC": SAC, "DQN": DQN}


def _largest_divisor(n: int, at_most: int) -> int:
    return max(d for d in range(1, max(1, min(n, at_most)) + 1) if n % d == 0)


def _ppo_sizes(total_timesteps: int) -> dict[str, int]:
    # PPO collects whole rollouts of n_steps: pick n_steps dividing the budget (so PPO takes
    # exactly total_timesteps steps), at most SB3's 2048 and small enough for >= 4 updates, and a
    # minibatch size dividing n_steps, at most SB3's 64.
    n_steps = _largest_divisor(total_timesteps, min(2048, max(1, total_timesteps // 4)))
    if n_steps < 16:  # an awkward budget (e.g. prime): accept a little overshoot instead
        n_steps = max(16, min(2048, total_timesteps // 4))
    return {"n_steps": n_steps, "batch_size": _largest_divisor(n_steps, 64)}


def _sb3_defaults(name: str, total_timesteps: int, pixel: bool = True) -> dict[str, Any]:
    if name == "PPO":
        return _ppo_sizes(total_timesteps)
    if not pixel:
        return {}  # state vectors: SB3's defaults (its 1e6-transition buffer is small here)
    # an image replay buffer of SB3's default 1e6 transitions would need many GB of RAM
    return {"buffer_size": int(min(100_000, max(1_000, total_timesteps)))}


def _mpc_defaults(total_timesteps: int) -> dict[str, Any]:
    # MPCAgent's own schedule (the one the online benchmarks measured, pixels and state alike),
    # shrunk for budgets too small to reach it: half the steps random, two refits after that
    own = inspect.signature(MPCAgent).parameters
    learning_starts = int(min(own["learning_starts"].default, total_timesteps // 2))
    cap_freq = own["train_freq"].default
    return {
        "learning_starts": learning_starts,
        "train_freq": int(max(1, min(cap_freq, (total_timesteps - learning_starts) // 2 or 1))),
    }


def _make_agent(
    algo: str,
    env_id: str,
    state_env_id: str,
    total_timesteps: int,
    seed: int,
    tensorboard_log: str | None,
    verbose: int,
    device: str,
    mpc_kwargs: dict[str, Any],
    sb3_kwargs: dict[str, dict[str, Any]],
    env_kwargs: dict[str, Any] | None,
    pixel: bool = True,
) -> tuple[BaseAlgorithm, Any]:
    """Build one agent with its training env; returns ``(agent, vec_env)``."""
    if algo == "MPC":
        env = make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs)
        kwargs = {**_mpc_defaults(total_timesteps), **mpc_kwargs}
        return MPCAgent(
            "auto",  # the agent's default model: the controlling pixel model, or MLP on state
            env,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            **kwargs,
        ), env
    name, _, suffix = algo.partition("-")
    on_state = suffix == "state"
    env = make_vec_env(
        state_env_id if on_state else env_id, n_envs=1, seed=seed, env_kwargs=env_kwargs
    )
    if on_state or not pixel:
        policy, policy_kwargs = "MlpPolicy", None
    else:
        if not is_image_space(env.observation_space):
            raise ValueError(
                f"{env_id} observations {env.observation_space} are not an SB3 image space "
                "(uint8 in [0, 255], (C, H, W)): CnnPolicy needs one"
            )
        h, w = env.observation_space.shape[1:]
        if min(h, w) < 36:
            raise ValueError(
                f"{env_id} images are {h}x{w}: SB3's NatureCNN needs at least 36x36, register the "
                "pixel env with a larger size"
            )
        policy, policy_kwargs = "CnnPolicy", {"normalize_images": True}
    kwargs = {**_sb3_defaults(name, total_timesteps, pixel), **sb3_kwargs.get(algo, {})}
    if policy_kwargs is not None:
        kwargs["policy_kwargs"] = {**policy_kwargs, **kwargs.get("policy_kwargs", {})}
    agent = _SB3[name](
        policy,
        env,
        tensorboard_log=tensorboard_log,
        verbose=verbose,
        seed=seed,
        device=device,
        **kwargs,
    )
    return agent, env
