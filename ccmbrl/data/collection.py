"""Collecting transitions from a pixel env: :func:`collect` with the ``uniform`` and ``rollout``
samplers."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from ccmbrl.data.dataset import TransitionDataset
from ccmbrl.envs import PixelObservation, base_env_id, find_pixel_wrapper, get_state_sampler
from ccmbrl.envs.dynamics import step_states
from ccmbrl.models.actions import space_action_dim, to_model_action

_CHUNK = 2048  # transitions per collection chunk (progress-bar granularity)


def _sample_actions(
    space: gym.Space, rng: np.random.Generator, shape: tuple[int, ...]
) -> np.ndarray:
    if isinstance(space, gym.spaces.Discrete):
        return rng.integers(space.start, space.start + space.n, size=shape, dtype=np.int64)
    if isinstance(space, gym.spaces.Box):
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(
                f"action space {space!r} is unbounded: uniform actions need finite bounds"
            )
        a = rng.uniform(space.low, space.high, size=(*shape, *space.shape))
        return a.astype(np.float32)
    raise TypeError(f"action space {space!r} is not supported: use a Box or Discrete action space")


def _policy_fn(
    policy: Any, space: gym.Space, rng: np.random.Generator
) -> Callable[[np.ndarray], Any]:
    if policy is None:

        def random_action(obs: np.ndarray) -> Any:
            action = _sample_actions(space, rng, (1,))[0]
            return int(action) if isinstance(space, gym.spaces.Discrete) else action

        return random_action
    if hasattr(policy, "predict"):  # an SB3 model or policy
        return lambda obs: policy.predict(obs, deterministic=False)[0]
    if callable(policy):
        return policy
    raise TypeError(f"policy={policy!r} must be None, a callable obs -> action, or have .predict()")


def _as_env(
    env: str | gym.Env, env_kwargs: dict[str, Any] | None
) -> tuple[gym.Env, str | None, bool]:
    if isinstance(env, str):
        made = gym.make(env, **(env_kwargs or {}))
        return made, env, True
    if isinstance(env, gym.Env):
        if env_kwargs:
            raise ValueError(
                "env_kwargs are only used with an env id: configure the instance instead"
            )
        return env, env.spec.id if env.spec is not None else None, False
    raise TypeError(f"env={env!r} must be a Gymnasium id or a gymnasium.Env (a pixel env)")


def _collect_uniform(
    env: gym.Env,
    pixel: PixelObservation,
    n: int,
    rng: np.random.Generator,
    seed: int | None,
    bar: tqdm,
) -> dict[str, np.ndarray]:
    base_id = base_env_id(env, default=None)
    if base_id is None:
        raise ValueError(
            "sampler='uniform' needs the base env id: create the base env with gym.make(id)"
        )
    draw = get_state_sampler(base_id)
    base, space, f = env.unwrapped, env.action_space, pixel.frames
    env.reset(seed=seed)  # seeds the base env's own generator (noise, if any)
    first = np.asarray(draw(rng, n), dtype=np.float64)
    d = first.shape[1]
    # s0 from the box, then f - 1 random actions build the history and one more the transition
    actions = _sample_actions(space, rng, (n, f))
    states = np.empty((n, f + 1, d))
    states[:, 0] = first
    reward, terminated = np.empty(n, np.float32), np.empty(n, bool)
    obs = np.empty((n, f, *pixel.size), np.uint8)
    next_obs = np.empty_like(obs)
    for lo in range(0, n, _CHUNK):
        hi = min(n, lo + _CHUNK)
        for k in range(f):  # the base env's own dynamics from each state (see envs.dynamics)
            nxt, r, term = step_states(base, states[lo:hi, k], actions[lo:hi, k])
            states[lo:hi, k + 1] = nxt
        reward[lo:hi], terminated[lo:hi] = r, term
        # Draw straight into the dataset: the history frames, then only the new next frame.
        flat_obs = obs[lo:hi].reshape((hi - lo) * f, *pixel.size)
        pixel.render_frames(states[lo:hi, :f].reshape(-1, d), out=flat_obs)
        pixel.render_frames(states[lo:hi, f], out=next_obs[lo:hi, -1])
        next_obs[lo:hi, :-1] = obs[lo:hi, 1:]
        bar.update(hi - lo)
    if f >= 2:  # the history action that moved the state to the last frame of obs
        prev = to_model_action(space, actions[:, -2]).numpy()
    else:
        prev = np.zeros((n, space_action_dim(space)), np.float32)
    return dict(
        obs=obs,
        action=actions[:, -1],
        next_obs=next_obs,
        state=states[:, -2],
        next_state=states[:, -1],
        reward=reward,
        terminated=terminated,
        prev_action=prev,
    )


def _collect_rollout(
    env: gym.Env, pixel: PixelObservation, n: int, act: Callable, seed: int | None, bar: tqdm
) -> dict[str, np.ndarray]:
    obs_buf = np.empty((n, pixel.frames, *pixel.size), np.uint8)
    next_buf = np.empty_like(obs_buf)
    actions, states, next_states = [], [], []
    reward, terminated = np.empty(n, np.float32), np.empty(n, bool)
    first = np.zeros(n, bool)  # an episode's first step: no action before it
    obs, info = env.reset(seed=seed)
    first[0] = True
    for i in range(n):
        action = act(obs)
        next_obs, r, term, trunc, next_info = env.step(action)
        obs_buf[i], next_buf[i], reward[i], terminated[i] = obs, next_obs, r, term
        actions.append(np.asarray(action))
        states.append(info["state"])
        next_states.append(next_info["state"])
        if term or trunc:  # a new episode: never a transition across the boundary
            obs, info = env.reset()
            if i + 1 < n:
                first[i + 1] = True
        else:
            obs, info = next_obs, next_info
        bar.update(1)
    action_arr = np.stack(actions)
    if isinstance(env.action_space, gym.spaces.Discrete):
        action_arr = action_arr.astype(np.int64).reshape(n)
    else:
        action_arr = action_arr.astype(np.float32).reshape(n, *env.action_space.shape)
    prev = np.roll(to_model_action(env.action_space, action_arr).numpy(), 1, axis=0)
    prev[first] = 0.0
    return dict(
        obs=obs_buf,
        action=action_arr,
        next_obs=next_buf,
        state=np.stack(states),
        next_state=np.stack(next_states),
        reward=reward,
        terminated=terminated,
        prev_action=prev,
    )


def _env_dt(env: gym.Env) -> float | None:
    """The env's time step from its task (``None`` for envs without one)."""
    from ccmbrl.tasks import TASKS

    task = TASKS.get(base_env_id(env, default=None) or "")
    return None if task is None else task.env_dt(env)


def collect(
    env: str | gym.Env,
    n: int,
    *,
    sampler: str = "uniform",
    policy: Any = None,
    seed: int | None = None,
    progress_bar: bool = False,
    env_kwargs: dict[str, Any] | None = None,
) -> TransitionDataset:
    """Collect ``n`` transitions from a pixel env.

    ``"uniform"``: the first history state s0 is drawn from the env's state box
    (:func:`ccmbrl.envs.get_state_sampler`), ``frames - 1`` uniform random actions step it to the
    current state (so the previous frame is one random action before it, the PCC convention:
    ``obs = [img s0, img s1]``, ``next_obs = [img s1, img s2]``), and a uniform action steps the
    base env's own dynamics (its unwrapped ``state`` is set, then ``step``) to the next state.
    ``"rollout"``: episodes from resets under ``policy`` (default: uniform random actions),
    never a transition across an episode boundary. Both write ``prev_action``, the model-space
    action before each ``obs``'s last frame (zeros at an episode's first step, and for
    ``frames=1`` uniform samples, whose observation has no history).

    :param env: a pixel env id (e.g. ``"ccmbrl/PixelPendulum-v1"``) or pixel env instance
    :param n: number of transitions
    :param sampler: ``"uniform"`` or ``"rollout"``
    :param policy: for ``"rollout"``: ``None`` (random), a callable ``obs -> action``, or an
        object with SB3's ``predict(obs, deterministic)``
    :param seed: seed of every random source (same seed, same dataset)
    :param progress_bar: show a tqdm progress bar
    :param env_kwargs: ``gym.make`` keyword arguments when ``env`` is an id (``{"dt": 0.1}``)
    :return: the dataset
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n <= 0:
        raise ValueError(f"n={n!r} must be a positive integer number of transitions, e.g. n=15000")
    if sampler not in ("uniform", "rollout"):
        raise ValueError(f"sampler={sampler!r} is unknown: use sampler='uniform' or 'rollout'")
    if sampler == "uniform" and policy is not None:
        raise ValueError(
            "policy is only used with sampler='rollout': drop policy= or change sampler"
        )
    env, env_id, owned = _as_env(env, env_kwargs)
    try:
        pixel = find_pixel_wrapper(env)
        rng = np.random.default_rng(seed)
        with tqdm(total=int(n), desc=f"collect {sampler}", disable=not progress_bar) as bar:
            if sampler == "uniform":
                arrays = _collect_uniform(env, pixel, int(n), rng, seed, bar)
            else:
                env.action_space.seed(seed)
                act = _policy_fn(policy, env.action_space, rng)
                arrays = _collect_rollout(env, pixel, int(n), act, seed, bar)
    finally:
        if owned:
            env.close()
    meta = {
        "sampler": sampler,
        "seed": seed,
        "base_env_id": base_env_id(env, default=None),
        "frames": pixel.frames,
        "size": list(pixel.size),
        "env_kwargs": env_kwargs or {},
        "dt": _env_dt(env),
    }
    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
    return TransitionDataset.from_tensors(
        **tensors,
        observation_space=pixel.observation_space,
        action_space=env.action_space,
        env_id=env_id,
        meta=meta,
    )
