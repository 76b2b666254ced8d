"""Gymnasium ids for pixel envs: ``register_pixel_env`` and the five built-in ``ccmbrl/`` ids."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ccmbrl.envs.renderers import get_renderer
from ccmbrl.envs.wrappers import PixelObservation, _check_frames, _check_image_size

# The names classic-control envs give their integration step (Pendulum and Acrobot ``dt``,
# CartPole ``tau``); the env itself says which it has, so no per-env table lives here (the
# tasks keep the facts about envs, ccmbrl.tasks.Task.dt_attribute).
_DT_NAMES = ("dt", "tau")


def make_pixel_env(
    *,
    base_env_id: str,
    size: Sequence[int],
    frames: int = 2,
    renderer: str | Callable[..., np.ndarray] | None = None,
    render_mode: str | None = None,
    dt: float | None = None,
    **kwargs: Any,
) -> PixelObservation:
    """Entry point of registered pixel envs: the base env (no time limit) in a PixelObservation.

    The time limit is applied once, outside, by ``gym.make`` from the registered
    ``max_episode_steps`` (copied from the base id), so ``gym.make(id, max_episode_steps=k)`` works.

    :param base_env_id: Gymnasium id of the base env
    :param size: image size ``(H, W)``
    :param frames: number of stacked frames
    :param renderer: ``None`` (the env's own ``render()``), a callable, or a key of ``RENDERERS``
    :param render_mode: render mode of the base env (``"rgb_array"`` for videos)
    :param dt: integration step of the base env (Pendulum ``dt``, CartPole ``tau``, Acrobot ``dt``)
    :param kwargs: passed to the base env's constructor (e.g. ``g=9.8`` for Pendulum)
    :return: the pixel env
    """
    if renderer is None and render_mode is None:
        render_mode = "rgb_array"  # the frames come from the base env's own render()
    # The outer gym.make adds the time limit, order enforcing and env checker once, outside.
    spec = dataclasses.replace(
        gym.spec(base_env_id), max_episode_steps=None, order_enforce=False, disable_env_checker=True
    )
    base = gym.make(spec, render_mode=render_mode, **kwargs)
    if dt is not None:
        attr = next(
            (a for a in _DT_NAMES if isinstance(getattr(base.unwrapped, a, None), (int, float))),
            None,
        )
        if attr is None:
            raise ValueError(
                f"dt={dt!r} is not supported for {base_env_id!r}: it has no integration-step "
                f"attribute ({' or '.join(_DT_NAMES)}); leave dt out for this env"
            )
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"dt={dt!r} must be a positive number of seconds, e.g. dt=0.1")
        setattr(base.unwrapped, attr, float(dt))
    return PixelObservation(base, size=size, frames=frames, renderer=renderer)


def register_pixel_env(
    env_id: str,
    base_env_id: str,
    *,
    size: Sequence[int],
    frames: int = 2,
    renderer: str | Callable[..., np.ndarray] | None = None,
    overwrite: bool = False,
    **kwargs: Any,
) -> None:
    """Register ``env_id`` as ``base_env_id`` observed through :class:`PixelObservation`.

    Dynamics, rewards, termination and time limit are the base id's. Works for any env
    registered with Gymnasium, a user's own included: without a renderer it must support
    ``render_mode="rgb_array"``. The ``ccmbrl/`` namespace is the package's own and is refused;
    an id registered already is refused unless this call repeats its registration exactly (a
    rerun notebook cell) or ``overwrite=True`` replaces it on purpose.

    :param env_id: the new id, e.g. ``"my/PixelAcrobot-v0"``
    :param base_env_id: a registered Gymnasium id, e.g. ``"Acrobot-v1"``
    :param size: image size ``(H, W)``
    :param frames: number of stacked frames
    :param renderer: ``None`` (the env's own ``render()``), a callable ``(state, size) -> uint8
        (H, W)``, or a key of ``RENDERERS``
    :param overwrite: replace an id registered already with other settings
    :param kwargs: default keyword arguments of the base env (``dt=`` too, where supported)
    """
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id={env_id!r} must be a non-empty string, e.g. 'my/PixelAcrobot-v0'")
    if env_id.startswith("ccmbrl/"):
        raise ValueError(
            f"env_id={env_id!r} is in the ccmbrl/ namespace, which holds the built-in pixel envs: "
            f"register it under your own, e.g. {'my/' + env_id.removeprefix('ccmbrl/')!r}"
        )
    _register(env_id, base_env_id, size, frames, renderer, overwrite=bool(overwrite), **kwargs)


def _register(
    env_id: str,
    base_env_id: str,
    size: Sequence[int],
    frames: int,
    renderer: str | Callable[..., np.ndarray] | None,
    *,
    overwrite: bool,
    **kwargs: Any,
) -> None:
    """:func:`register_pixel_env` without the namespace rule (the built-ins use it)."""
    size = _check_image_size(size)
    frames = _check_frames(frames)
    if renderer is not None:
        get_renderer(renderer)  # fail now, not at gym.make
    try:
        base_spec = gym.spec(base_env_id)
    except gym.error.Error as e:
        raise ValueError(
            f"base_env_id={base_env_id!r} is not a registered Gymnasium id ({e}): register the "
            "base env first with gymnasium.register"
        ) from None
    env_kwargs = dict(
        base_env_id=base_env_id, size=size, frames=frames, renderer=renderer, **kwargs
    )
    old = gym.registry.get(env_id)
    if old is not None and not overwrite:
        if old.entry_point is make_pixel_env and old.kwargs == env_kwargs:
            return  # the same registration again: nothing changes
        raise ValueError(
            f"env_id={env_id!r} is registered already (with kwargs {old.kwargs}): pick a new "
            "id, or pass overwrite=True to replace it"
        )
    if old is not None:
        del gym.registry[env_id]  # gymnasium would warn about the override otherwise
    gym.register(
        id=env_id,
        entry_point=make_pixel_env,
        max_episode_steps=base_spec.max_episode_steps,
        reward_threshold=base_spec.reward_threshold,
        nondeterministic=base_spec.nondeterministic,
        kwargs=env_kwargs,
    )


# Renderers are given by name so the registered kwargs stay plain (JSON-able) values.
BUILTIN_PIXEL_ENVS: dict[str, tuple[str, tuple[int, int]]] = {
    "ccmbrl/PixelPendulum-v1": ("Pendulum-v1", (48, 48)),
    "ccmbrl/PixelCartPole-v1": ("CartPole-v1", (80, 80)),
    "ccmbrl/PixelAcrobot-v1": ("Acrobot-v1", (64, 64)),
    "ccmbrl/PixelMountainCar-v0": ("MountainCar-v0", (64, 64)),
    "ccmbrl/PixelMountainCarContinuous-v0": ("MountainCarContinuous-v0", (64, 64)),
}

for _env_id, (_base, _size) in BUILTIN_PIXEL_ENVS.items():
    _register(_env_id, _base, _size, 2, _base, overwrite=False)
