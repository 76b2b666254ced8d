"""Registration: :func:`register_env` (an env's record, and its pixel id with Gymnasium),
:func:`register_pixel_env` (a pixel id of any Gymnasium env) and :func:`get_env_record`."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ccmbrl.envs.record import _RECORDS, EnvRecord, RecordView
from ccmbrl.envs.renderers import get_renderer
from ccmbrl.envs.wrappers import PixelObservation, _check_frames, _check_image_size, base_env_id

# The names classic-control envs give their integration step (Pendulum and Acrobot ``dt``,
# CartPole ``tau``); the env itself says which it has, so a user's env without a record gets
# ``dt=`` too (the records name theirs as EnvRecord.dt_attribute, for reading the step back).
_DT_NAMES = ("dt", "tau")

#: The package's own namespace of pixel ids (the built-in records' pixel versions).
BUILTIN_NAMESPACE = "ccmbrl/"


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
    if env_id.startswith(BUILTIN_NAMESPACE):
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


def register_env(record: EnvRecord, *, overwrite: bool = False) -> EnvRecord:
    """Register (or replace) the record of a base env: the one registration of an env's facts.

    Every fact ccmbrl asks about the env comes from the record: its renderer, state sampler,
    task (goal, horizon, termination), oracle facts and default protocol. When the record names
    a ``pixel_id``, that id is registered with Gymnasium too, as :func:`register_pixel_env` would
    (the renderer given by the base id's name, so the registered kwargs stay plain values).
    Registering the same record again (a rerun notebook cell) changes nothing; a pixel id
    registered already with other settings is refused unless ``overwrite=True``.

    :param record: the :class:`EnvRecord`
    :param overwrite: replace a pixel id registered already with other settings
    :return: the record
    """
    return _register_record(record, builtin=False, overwrite=bool(overwrite))


def _register_record(record: EnvRecord, *, builtin: bool, overwrite: bool = False) -> EnvRecord:
    """:func:`register_env`, with the ``ccmbrl/`` pixel namespace open to the built-in records."""
    if not isinstance(record, EnvRecord):
        raise TypeError(
            f"record={record!r} is not a ccmbrl.envs.EnvRecord: build one with "
            "EnvRecord(base_id, ...)"
        )
    if record.pixel_model_kwargs and not builtin:
        warnings.warn(
            f"pixel_model_kwargs={dict(record.pixel_model_kwargs)!r} of {record.base_id!r} is "
            "deprecated: it is a model option, not a fact of the env. Describe the env with "
            "configuration=(...) ('angle' or 'linear' per position coordinate) and pass model "
            "options to the model itself",
            DeprecationWarning,
            stacklevel=3,
        )
    pixel_id = record.pixel_id
    if pixel_id is not None:
        if not builtin and pixel_id.startswith(BUILTIN_NAMESPACE):
            raise ValueError(
                f"pixel_id={pixel_id!r} is in the ccmbrl/ namespace, which holds the built-in "
                f"pixel envs: name it in your own, e.g. "
                f"{'my/' + pixel_id.removeprefix(BUILTIN_NAMESPACE)!r}"
            )
        if record.image_size is None:
            raise ValueError(
                f"pixel_id={pixel_id!r} needs the image size of its frames: pass "
                "EnvRecord(..., image_size=(H, W)), e.g. image_size=(64, 64)"
            )
    old = _RECORDS.get(record.base_id)
    _RECORDS[record.base_id] = record  # first, so the pixel id can name the record's renderer
    try:
        if pixel_id is not None:
            renderer = None if record.renderer is None else record.base_id
            _register(
                pixel_id, record.base_id, record.image_size, record.frames, renderer,
                overwrite=overwrite,
            )  # fmt: skip
    except BaseException:
        if old is None:
            del _RECORDS[record.base_id]
        else:
            _RECORDS[record.base_id] = old
        raise
    return record


def get_env_record(env: Any) -> EnvRecord:
    """The record of an env: of a base env id, a registered pixel id's base, or an env instance.

    :param env: e.g. ``"Pendulum-v1"``, ``"ccmbrl/PixelPendulum-v1"`` or an env (any wrappers)
    :return: the record
    """
    base = base_env_id(env)
    record = _RECORDS.get(base)
    if record is None:
        raise ValueError(
            f"no env record is registered for {base!r} (known: {sorted(_RECORDS)}): register one "
            f"with ccmbrl.envs.register_env(EnvRecord({base!r}, ...))"
        )
    return record


#: Every env record, by base id (read-only; :func:`register_env` writes it).
ENV_RECORDS: RecordView[EnvRecord] = RecordView("ENV_RECORDS", lambda record: record)

#: The built-in pixel envs: ``{pixel id: (base id, image size)}``, a read-only view of the records
#: whose pixel id is in the ``ccmbrl/`` namespace.
BUILTIN_PIXEL_ENVS: RecordView[tuple[str, tuple[int, int]]] = RecordView(
    "BUILTIN_PIXEL_ENVS",
    lambda record: (
        (record.base_id, record.image_size)
        if (record.pixel_id or "").startswith(BUILTIN_NAMESPACE)
        else None
    ),
    key=lambda record: record.pixel_id,
    register_with="ccmbrl.envs.register_env(EnvRecord(..., pixel_id=...))",
)
