"""``PixelObservation``: stacked low-resolution grayscale frames as the observation of any env."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import (
    AddRenderObservation,
    FrameStackObservation,
    GrayscaleObservation,
    ResizeObservation,
)

from ccmbrl.envs.renderers import Renderer, _check_size, get_renderer, render_batch


def _check_frames(frames: Any) -> int:
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames={frames!r} must be an integer >= 1: pass e.g. frames=2")
    return int(frames)


def _check_image_size(size: Any) -> tuple[int, int]:
    """An image size ``(H, W)`` of two positive integers (no strings, floats or bools)."""
    if isinstance(size, (str, bytes)) or not isinstance(size, (Sequence, np.ndarray)):
        raise ValueError(
            f"size={size!r} is not an (H, W) pair of integers: pass e.g. size=(48, 48)"
        )
    values = list(size)
    if len(values) != 2 or not all(
        isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in values
    ):
        raise ValueError(
            f"size={size!r} must be two integers (H, W) of pixels: pass e.g. size=(48, 48)"
        )
    return _check_size(values)


class _CheckedRenderer:
    """A user's renderer callable whose every image is checked (shape, finite, 0..255) → uint8."""

    def __init__(self, fn: Callable[..., np.ndarray]) -> None:
        self.fn = fn
        self.__wrapped__ = fn
        self.name = getattr(fn, "__qualname__", None) or repr(fn)

    def __call__(self, state: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        img = np.asarray(self.fn(state, size))
        if img.shape != tuple(size):
            raise ValueError(
                f"renderer {self.name} returned an image of shape {img.shape} for size {size}: "
                "return a grayscale (H, W) array"
            )
        if img.dtype == np.uint8:
            return img
        if not (np.issubdtype(img.dtype, np.integer) or np.issubdtype(img.dtype, np.floating)):
            raise TypeError(
                f"renderer {self.name} returned dtype {img.dtype}: return uint8 (H, W) intensities"
            )
        if not np.isfinite(img).all() or img.min() < 0 or img.max() > 255:
            lo, hi = np.nanmin(img), np.nanmax(img)
            raise ValueError(
                f"renderer {self.name} returned values in [{lo}, {hi}] (or NaN/inf), outside "
                "0..255: return uint8 (H, W) intensities, e.g. "
                "np.clip(img, 0, 255).astype(np.uint8)"
            )
        return np.rint(img).astype(np.uint8)

    def __repr__(self) -> str:
        return f"checked({self.fn!r})"


class PixelObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Observations are uint8 ``(frames, H, W)`` grayscale images of the scene.

    Frame 0 is the oldest image and the last frame the current one; on reset every frame is the
    first image (Gymnasium's ``FrameStackObservation`` padding). ``info["state"]`` holds a float64
    copy of the true state (``env.unwrapped.state``) after reset and every step.

    With ``renderer=None`` the frames come from the env's own ``render()`` through Gymnasium's
    wrappers (``AddRenderObservation`` → ``GrayscaleObservation`` → ``ResizeObservation`` →
    ``FrameStackObservation``); the env must have ``render_mode="rgb_array"``. With a renderer (a
    callable ``renderer(state, size) -> uint8 (H, W)`` or a key of ``RENDERERS``) the frames are
    drawn straight from ``env.unwrapped.state``, which is far faster.

    :param env: the env to wrap
    :param size: image size ``(H, W)``
    :param frames: number of stacked frames
    :param renderer: ``None`` (use ``env.render()``), a callable, or a key of ``RENDERERS``
    """

    def __init__(
        self,
        env: gym.Env,
        size: Sequence[int] = (48, 48),
        frames: int = 2,
        renderer: str | Callable[..., np.ndarray] | None = None,
    ) -> None:
        self.size = _check_image_size(size)
        self.frames = _check_frames(frames)
        gym.utils.RecordConstructorArgs.__init__(
            self, size=self.size, frames=self.frames, renderer=renderer
        )
        #: Gymnasium id of the base env, read before an outer ``gym.make`` renames the spec
        self.base_env_id: str | None = spec.id if (spec := env.unwrapped.spec) is not None else None
        self.renderer = None if renderer is None else get_renderer(renderer)
        if self.renderer is not None and not isinstance(self.renderer, Renderer):
            self.renderer = _CheckedRenderer(self.renderer)  # a user's callable: check its images
        if self.renderer is None:
            if env.render_mode != "rgb_array":
                raise ValueError(
                    f"{self.base_env_id or env!r} has render_mode={env.render_mode!r} and no "
                    "renderer was given: create it with gym.make(..., render_mode='rgb_array') "
                    "or pass renderer=callable(state, size) -> uint8 (H, W)"
                )
            self._gray = GrayscaleObservation(AddRenderObservation(env, render_only=True))
            self._resize = ResizeObservation(self._gray, self.size)
            self._stack = FrameStackObservation(self._resize, self.frames, padding_type="reset")
            super().__init__(self._stack)
        else:
            super().__init__(env)
            self._obs = np.zeros((self.frames, *self.size), dtype=np.uint8)
        self.observation_space = gym.spaces.Box(
            0, 255, shape=(self.frames, *self.size), dtype=np.uint8
        )

    # -- true state ----------------------------------------------------------------------------
    def _true_state(self) -> np.ndarray | None:
        state = getattr(self.env.unwrapped, "state", None)
        return None if state is None else np.array(state, dtype=np.float64)

    def _with_state(self, info: dict[str, Any], state: np.ndarray | None = None) -> dict[str, Any]:
        state = self._true_state() if state is None else state
        if state is not None:
            info = dict(info)
            info["state"] = state
        return info

    # -- frames ----------------------------------------------------------------------------------
    def render_frames(self, states: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Images of the given true states, as this wrapper would draw them.

        :param states: true states, shape ``(N, d)``
        :param out: optional uint8 ``(N, H, W)`` array to draw into
        :return: uint8 images ``(N, H, W)``
        """
        states = np.asarray(states, dtype=np.float64)
        if self.renderer is not None:
            return render_batch(self.renderer, states, self.size, out=out)
        # Gymnasium's own chain: put each state in the env, render, gray, resize; then restore.
        base = self.env.unwrapped
        saved = getattr(base, "state", None)
        if out is None:
            out = np.empty((len(states), *self.size), dtype=np.uint8)
        try:
            for i, s in enumerate(states):
                base.state = s.copy()
                out[i] = self._resize.observation(self._gray.observation(base.render()))
        finally:
            base.state = saved
        return out

    def set_state(self, state: np.ndarray) -> np.ndarray:
        """Put the base env in ``state`` with an at-rest history (every frame its image).

        :param state: the true state to set, shape ``(d,)``
        :return: the new observation ``(frames, H, W)``
        """
        base = self.env.unwrapped
        state = np.array(state, dtype=np.float64).reshape(-1)
        base.state = state.copy()
        if hasattr(base, "steps_beyond_terminated"):  # CartPole: a fresh, non-terminal episode
            base.steps_beyond_terminated = None
        if hasattr(base, "last_u"):  # Pendulum: no torque arrow in its own render
            base.last_u = None
        frame = self.render_frames(state[None])[0]
        if self.renderer is not None:
            self._obs[:] = frame
            return self._obs.copy()
        for _ in range(self.frames):
            self._stack.obs_queue.append(frame.copy())
        return np.stack(list(self._stack.obs_queue)).astype(np.uint8)

    # -- gymnasium API ---------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the env; the history is padded with the first image.

        :param seed: seed of the base env's reset
        :param options: reset options of the base env
        :return: ``(obs, info)`` with ``info["state"]``
        """
        obs, info = self.env.reset(seed=seed, options=options)
        state = self._true_state()
        if self.renderer is not None and state is None:
            raise TypeError(
                f"{type(self.env.unwrapped).__name__} has no .state to draw from: use "
                "renderer=None (its own render_mode='rgb_array' frames) for this env"
            )
        if self.renderer is not None:
            self._obs[:] = self.renderer(state, self.size)
            obs = self._obs.copy()
        return obs, self._with_state(info, state)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Step the env and push the new image onto the frame stack.

        :param action: an action of the env's action space (a NaN or inf one is refused before
            it reaches the base env, whose state it would poison)
        :return: ``(obs, reward, terminated, truncated, info)`` with ``info["state"]``
        """
        if isinstance(self.action_space, gym.spaces.Box):
            try:
                finite = bool(np.isfinite(np.asarray(action, dtype=np.float64)).all())
            except (TypeError, ValueError):
                finite = True  # not numeric: the base env explains
            if not finite:
                raise ValueError(
                    f"action {action!r} contains NaN or inf: pass a finite action of "
                    f"{self.action_space} (the env state is unchanged)"
                )
        obs, reward, terminated, truncated, info = self.env.step(action)
        state = self._true_state()
        if self.renderer is not None:
            self._obs[:-1] = self._obs[1:]
            self._obs[-1] = self.renderer(state, self.size)
            obs = self._obs.copy()
        return obs, reward, terminated, truncated, self._with_state(info, state)


def find_pixel_wrapper(env: gym.Env) -> PixelObservation:
    """The :class:`PixelObservation` layer inside a (possibly further wrapped) env.

    :param env: a pixel env, e.g. from ``gym.make("ccmbrl/PixelPendulum-v1")``
    :return: its ``PixelObservation`` wrapper
    """
    layer = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, PixelObservation):
            return layer
        layer = layer.env
    raise TypeError(
        f"{env!r} has no PixelObservation wrapper: create it with gym.make('ccmbrl/Pixel...') or "
        "wrap it with ccmbrl.envs.PixelObservation(env, size=(H, W))"
    )


def reset_to_state(
    env: gym.Env, state: np.ndarray, *, seed: int | None = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """Reset a pixel env, then put its base env in ``state`` at rest (every frame shows ``state``).

    :param env: a pixel env (anything wrapping a :class:`PixelObservation`)
    :param state: the true state to start from, shape ``(d,)``
    :param seed: seed of the reset
    :return: ``(obs, info)``: the new observation and the reset info with ``info["state"]``
    """
    pixel = find_pixel_wrapper(env)
    _, info = env.reset(seed=seed)
    obs = pixel.set_state(state)
    return obs, pixel._with_state(info)


class _Raise:
    """base_env_id's "no default given": raise when the id cannot be told (a named sentinel, so
    the signature reads the same in every process and in the API reference)."""

    def __repr__(self) -> str:
        return "<raise>"


_RAISE = _Raise()


def base_env_id(env: gym.Env | str | Any, *, default: Any = _RAISE) -> str | Any:
    """The Gymnasium id of the base env under a pixel env (e.g. ``"Pendulum-v1"``): the one
    base-id lookup that every module asks.

    :param env: a pixel env or a plain Gymnasium env, a vector env of them (an SB3 ``VecEnv``:
        its first env is asked), or an env id (a registered pixel id gives its base id; any other
        id is returned as it is)
    :param default: returned instead of raising when the base id cannot be told (as ``getattr``)
    :return: the base env id
    :raises ValueError: when it cannot be told and no ``default`` is given
    """
    if isinstance(env, str):
        try:
            return gym.spec(env).kwargs.get("base_env_id") or env
        except gym.error.Error:  # not registered (e.g. a dataset's id from another session)
            return env
    found = None
    if isinstance(env, gym.Env):
        try:
            found = find_pixel_wrapper(env).base_env_id
        except TypeError:
            found = env.unwrapped.spec.id if env.unwrapped.spec is not None else None
    elif callable(getattr(env, "get_attr", None)):  # an SB3 VecEnv, duck-typed (no SB3 import)
        try:
            found = env.get_attr("base_env_id", indices=[0])[0]
        except AttributeError:  # not a pixel env: its own spec
            spec = env.get_attr("spec", indices=[0])[0]
            found = None if spec is None else spec.kwargs.get("base_env_id") or spec.id
    if found is None:
        if default is not _RAISE:
            return default
        raise ValueError(
            f"cannot tell the base env id of {env!r}: pass a Gymnasium env (or an id, or an SB3 "
            "VecEnv) whose base env was created with gym.make(id), so it carries a spec"
        )
    return found
