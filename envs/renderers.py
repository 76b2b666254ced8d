"""Fast OpenCV renderers that draw the classic-control scenes straight from the true state.

Each renderer reproduces the geometry of Gymnasium's own pygame picture (same screen layout,
same grey levels after Gymnasium's ``GrayscaleObservation``), mapped onto the target size the way
``ResizeObservation`` squashes the full-size frame, but it draws only the small image: fixed parts
(tracks, hills, flags) are rendered once per size at full resolution and area-resized; moving
parts are filled as polygons at ``supersample``× the target size with sub-pixel precision and
area-averaged down, which anti-aliases them. No torque arrow is drawn for Pendulum (it shows the
last action, not the state).

A scene is described once, by :meth:`Renderer._parts`: polygons in Gymnasium's screen units, each
rotated by an angle and moved by an offset that depend on the state. The same description serves
a whole batch (NumPy over states) and a single state (plain floats, far fewer NumPy calls, which
keeps a pixel-env step cheap); both paths do the same floating-point operations in the same order,
so they draw identical images. The drawing primitives (canvas, polygons, placement) are in
:mod:`ccmbrl.envs._raster`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

# the drawing primitives; _check_size is also imported from here (by the wrappers)
from ccmbrl.envs._raster import (
    _LINE,
    _SCALAR,
    _SHIFT,
    Part,
    _Canvas,
    _capsule,
    _check_size,
    _disc,
    _place_batch,
    _place_one,
    _rect,
)
from ccmbrl.envs.record import RecordView

# Grey levels of Gymnasium's colours after GrayscaleObservation (0.2125 R + 0.7154 G + 0.0721 B).
_WHITE = 255
_BLACK = 0
_PENDULUM_ROD = 103  # (204, 77, 77)
_POLE = 158  # (202, 152, 101)
_AXLE = 136  # (129, 132, 203)
_LINK = 160  # (0, 204, 204)
_JOINT = 189  # (204, 204, 0)
_WHEEL = 128  # (128, 128, 128)
_FLAG = 189  # (204, 204, 0)


class Renderer:
    """Base class: ``renderer(state, size) -> uint8 (H, W)`` and a batched :meth:`render_batch`.

    Subclasses set ``native`` (Gymnasium's screen ``(width, height)``) and ``state_dim``,
    implement :meth:`_parts` (the moving polygons, drawn in order), and optionally
    :meth:`_draw_static` (the fixed parts under them).

    :param supersample: drawing resolution factor for the moving parts (1 = draw at target size)
    """

    native: tuple[int, int] = (500, 500)
    state_dim: int = 0
    _chunk = 512  # images per stacked resize: bounds the scratch canvas to a few MB

    def __init__(self, supersample: int = 2) -> None:
        if int(supersample) < 1:
            raise ValueError(f"supersample={supersample!r} must be >= 1: pass e.g. supersample=2")
        self.supersample = int(supersample)

    def _parts(self, cols: Sequence[Any], xp: Any) -> list[Part]:
        """The moving polygons for state columns ``cols`` (arrays with ``xp=np``, or floats)."""
        raise NotImplementedError

    def __call__(self, state: np.ndarray, size: Sequence[int]) -> np.ndarray:
        """Render one state.

        :param state: the env's true state, shape ``(state_dim,)``
        :param size: output ``(H, W)``
        :return: uint8 grayscale image ``(H, W)``
        """
        cols = np.asarray(state, dtype=np.float64).ravel().tolist()
        if len(cols) != self.state_dim:
            raise ValueError(
                f"{type(self).__name__} needs a state of {self.state_dim} numbers, got {state!r}"
            )
        h, w = _check_size(size)
        cv, background = self._context(h, w, self.supersample)
        canvas = background.copy()
        for part in self._parts(cols, _SCALAR):
            cv2.fillConvexPoly(canvas, _place_one(cv, part), part[4], _LINE, _SHIFT)
        return self._finish(canvas[None], h, w)[0]

    def render_batch(
        self, states: np.ndarray, size: Sequence[int], out: np.ndarray | None = None
    ) -> np.ndarray:
        """Render many states at once.

        :param states: true states, shape ``(N, state_dim)``
        :param size: output ``(H, W)``
        :param out: optional uint8 ``(N, H, W)`` array to draw into (e.g. a slice of a dataset)
        :return: uint8 grayscale images ``(N, H, W)``
        """
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.state_dim:
            raise ValueError(
                f"{type(self).__name__} needs states of shape (N, {self.state_dim}), got "
                f"{states.shape}: pass the env's unwrapped .state values stacked along axis 0"
            )
        h, w = _check_size(size)
        k = self.supersample
        cv, background = self._context(h, w, k)
        if out is None:
            out = np.empty((len(states), h, w), dtype=np.uint8)
        elif out.shape != (len(states), h, w) or out.dtype != np.uint8:
            raise ValueError(
                f"out has shape {out.shape} {out.dtype}; need ({len(states)}, {h}, {w}) uint8"
            )
        for start in range(0, len(states), self._chunk):
            chunk = states[start : start + self._chunk]
            canvas = np.empty((len(chunk), k * h, k * w), dtype=np.uint8)
            canvas[:] = background
            parts = self._parts(list(chunk.T), np)
            # Trailing parts at a fixed place (the pendulum's axle) are stamped on the whole chunk
            # at once; they set the same pixels a per-image fill would.
            stamps = []
            while parts and parts[-1][1] is None and all(np.ndim(v) == 0 for v in parts[-1][2:4]):
                stamps.insert(0, parts.pop())
            placed = [(_place_batch(cv, p, len(chunk)), p[4]) for p in parts]
            if len(placed) == 1:
                (pts, color), fill = placed[0], cv2.fillConvexPoly
                for img, poly in zip(canvas, pts):
                    fill(img, poly, color, _LINE, _SHIFT)
            else:
                for i, img in enumerate(canvas):
                    for pts, color in placed:
                        cv2.fillConvexPoly(img, pts[i], color, _LINE, _SHIFT)
            for part in stamps:
                mask = np.zeros(canvas.shape[1:], dtype=np.uint8)
                cv2.fillConvexPoly(mask, _place_one(cv, part), 1, _LINE, _SHIFT)
                canvas[:, mask.astype(bool)] = part[4]
            out[start : start + len(chunk)] = self._finish(canvas, h, w)
        return out

    def _finish(self, canvas: np.ndarray, h: int, w: int) -> np.ndarray:
        """Area-resize a stacked (n, kH, kW) canvas to (n, H, W)."""
        n, k = len(canvas), self.supersample
        if k == 1:
            small = canvas
        else:  # one resize of the stacked chunk: the factor k is exact, so images never mix
            stacked = canvas.reshape(n * k * h, k * w)
            small = cv2.resize(stacked, (w, n * h), interpolation=cv2.INTER_AREA)
            small = small.reshape(n, h, w)
        return small

    @functools.lru_cache(maxsize=32)  # noqa: B019  (a handful of sizes per renderer instance)
    def _context(self, h: int, w: int, k: int) -> tuple[_Canvas, np.ndarray]:
        """Per-size drawing context: canvas transform and supersampled background."""
        return _Canvas(self.native, (k * h, k * w)), self._background(k * h, k * w)

    @functools.lru_cache(maxsize=32)  # noqa: B019
    def _background(self, h: int, w: int) -> np.ndarray:
        """The fixed parts drawn at full resolution, area-resized to ``(h, w)``."""
        full = np.full((self.native[1], self.native[0]), _WHITE, dtype=np.uint8)
        native_canvas = _Canvas(self.native, (self.native[1], self.native[0]))
        self._draw_static(full, native_canvas)
        if (h, w) == full.shape:
            return full
        return cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        """Draw the fixed parts under the moving ones (default: nothing)."""


class PendulumRenderer(Renderer):
    """Pendulum-v1: pivot at the centre, θ = 0 up, positive θ counter-clockwise (as Gymnasium)."""

    native = (500, 500)
    state_dim = 2

    def _parts(self, cols: Sequence[Any], xp: Any) -> list[Part]:
        scale = 500 / 4.4  # Gymnasium: rod of length 1, width 0.2, round ends, turned by θ + π/2
        rod = _capsule(1.0 * scale, 0.1 * scale)
        axle = _disc(float(int(0.05 * scale)))
        return [
            (rod, cols[0] + np.pi / 2, 250.0, 250.0, _PENDULUM_ROD),
            (axle, None, 250.0, 250.0, _BLACK),
        ]


class CartPoleRenderer(Renderer):
    """CartPole-v1: 600×400 screen, x = 0 at the centre (±2.4 m spans the width), pole up at θ = 0.

    :param pole_length: half pole length of the env (CartPole's ``length``)
    :param x_threshold: the env's ``x_threshold`` (sets the world width like Gymnasium)
    :param supersample: drawing resolution factor for the moving parts
    """

    native = (600, 400)
    state_dim = 4

    def __init__(
        self, pole_length: float = 0.5, x_threshold: float = 2.4, supersample: int = 2
    ) -> None:
        super().__init__(supersample)
        self.pole_length = float(pole_length)
        self.x_threshold = float(x_threshold)

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        # The track at carty = 100. Gymnasium draws it last, but only the (black) cart can cover
        # it: the pole and axle never reach below y = 100.4, so drawing it first is the same.
        img[cv.native_h - 100] = _BLACK

    def _parts(self, cols: Sequence[Any], xp: Any) -> list[Part]:
        scale = 600 / (2 * self.x_threshold)
        polelen, polewidth = scale * 2 * self.pole_length, 10.0
        cartx = cols[0] * scale + 600 / 2.0
        carty, axleoffset = 100.0, 30.0 / 4.0
        cart = _rect(-25.0, 25.0, 15.0, -15.0)
        pole = _rect(-polewidth / 2, polewidth / 2, polelen - polewidth / 2, -polewidth / 2)
        axle = _disc(float(int(polewidth / 2)))
        return [
            (cart, None, cartx, carty, _BLACK),
            (pole, -cols[2], cartx, carty + axleoffset, _POLE),
            (axle, None, xp.trunc(cartx), float(int(carty + axleoffset)), _AXLE),
        ]


class AcrobotRenderer(Renderer):
    """Acrobot-v1: fixed joint at the centre, both links hanging down at θ1 = θ2 = 0."""

    native = (500, 500)
    state_dim = 4

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        scale = 500 / 4.4
        y = int(round(cv.native_h - (1 * scale + 250)))  # the goal line, one link above the joint
        img[y, int(-2.2 * scale + 250) : int(2.2 * scale + 250) + 1] = _BLACK

    def _parts(self, cols: Sequence[Any], xp: Any) -> list[Part]:
        scale, offset = 500 / 4.4, 250.0
        link = _rect(0.0, 1.0 * scale, 0.1 * scale, -0.1 * scale)
        joint = _disc(float(int(0.1 * scale)))
        # Gymnasium's elbow: (L1 sin θ1, -L1 cos θ1) · scale (its p1 with x and y swapped)
        ex = xp.sin(cols[0]) * scale + offset
        ey = -xp.cos(cols[0]) * scale + offset
        return [
            (link, cols[0] - np.pi / 2, offset, offset, _LINK),
            (joint, None, offset, offset, _JOINT),
            (link, cols[0] + cols[1] - np.pi / 2, ex, ey, _LINK),
            (joint, None, xp.trunc(ex), xp.trunc(ey), _JOINT),
        ]


class MountainCarRenderer(Renderer):
    """MountainCar-v0 / MountainCarContinuous-v0: hill y = 0.45 sin 3x + 0.55, flag at the goal.

    :param goal_position: where the flag stands (0.5 discrete, 0.45 continuous)
    :param supersample: drawing resolution factor for the moving parts
    """

    native = (600, 400)
    state_dim = 2

    def __init__(self, goal_position: float = 0.5, supersample: int = 2) -> None:
        super().__init__(supersample)
        self.goal_position = float(goal_position)
        self.min_position, self.max_position = -1.2, 0.6
        self.scale = 600 / (self.max_position - self.min_position)

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        xs = np.linspace(self.min_position, self.max_position, 100)
        ys = np.sin(3 * xs) * 0.45 + 0.55
        pts = cv.points((xs - self.min_position) * self.scale, ys * self.scale)
        cv2.polylines(img, [pts], False, _BLACK, 1, cv2.LINE_AA, _SHIFT)
        flagx = int((self.goal_position - self.min_position) * self.scale)
        flagy1 = int((np.sin(3 * self.goal_position) * 0.45 + 0.55) * self.scale)
        flagy2 = flagy1 + 50
        img[cv.native_h - flagy2 : cv.native_h - flagy1 + 1, flagx] = _BLACK
        tri_x = np.array([flagx, flagx, flagx + 25], dtype=np.float64)
        tri_y = np.array([flagy2, flagy2 - 10, flagy2 - 5], dtype=np.float64)
        cv2.fillPoly(img, [cv.points(tri_x, tri_y)], _FLAG, cv2.LINE_AA, _SHIFT)

    def _parts(self, cols: Sequence[Any], xp: Any) -> list[Part]:
        pos = cols[0]
        angle = xp.cos(3 * pos)  # Gymnasium tilts the car by cos(3x) radians
        base_x = (pos - self.min_position) * self.scale
        base_y = 10 + (xp.sin(3 * pos) * 0.45 + 0.55) * self.scale
        c, s = xp.cos(angle), xp.sin(angle)
        wheel = _disc(float(int(20 / 2.5)))
        parts = [(_rect(-20.0, 20.0, 20.0, 0.0), angle, base_x, base_y, _BLACK)]
        for dx in (10.0, -10.0):  # wheel centres: (±10, 0) turned with the car, truncated
            wx, wy = xp.trunc(c * dx + base_x), xp.trunc(s * dx + base_y)
            parts.append((wheel, None, wx, wy, _WHEEL))
        return parts


#: The renderers of the env records, by Gymnasium base id (a read-only view: each record says its
#: own, ``EnvRecord(renderer=...)``); each is ``renderer(state, size) -> uint8 (H, W)``.
RENDERERS: RecordView[Callable[..., np.ndarray]] = RecordView(
    "RENDERERS",
    lambda record: record.renderer,
    register_with="ccmbrl.envs.register_env(EnvRecord(base_id, renderer=...))",
)


def get_renderer(renderer: str | Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Resolve a renderer given by base id (the renderer of that env's record) or as a callable.

    :param renderer: a base id whose record has a renderer (a key of :data:`RENDERERS`), or a
        callable ``(state, size) -> uint8 (H, W)``
    :return: the renderer callable
    """
    if callable(renderer):
        return renderer
    if isinstance(renderer, str):
        if renderer not in RENDERERS:
            raise ValueError(
                f"no renderer named {renderer!r}: use one of {sorted(RENDERERS)} or pass a "
                "callable renderer(state, size) -> uint8 (H, W)"
            )
        return RENDERERS[renderer]
    raise TypeError(
        f"renderer={renderer!r} is neither a callable nor a name in RENDERERS: pass a callable "
        "renderer(state, size) -> uint8 (H, W), a key of RENDERERS, or None"
    )


def render_batch(
    renderer: Callable[..., np.ndarray],
    states: np.ndarray,
    size: Sequence[int],
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Render ``(N, d)`` states with any renderer, using its batched path when it has one.

    :param renderer: a renderer callable (a :class:`Renderer` renders the batch in one call)
    :param states: true states, shape ``(N, d)``
    :param size: output ``(H, W)``
    :param out: optional uint8 ``(N, H, W)`` array to draw into
    :return: uint8 images ``(N, H, W)``
    """
    if isinstance(renderer, Renderer):
        return renderer.render_batch(states, size, out=out)
    h, w = _check_size(size)
    states = np.asarray(states, dtype=np.float64)
    if out is None:
        out = np.empty((len(states), h, w), dtype=np.uint8)
    for i, s in enumerate(states):
        out[i] = renderer(s, (h, w))
    return out


def render_states(base_id: str, states: np.ndarray, size: Sequence[int]) -> np.ndarray:
    """Render a batch of true states of a base env with its fast renderer.

    :param base_id: Gymnasium id of the base env (a key of :data:`RENDERERS`)
    :param states: true states, shape ``(N, d)``
    :param size: output ``(H, W)``
    :return: uint8 grayscale images ``(N, H, W)``
    """
    return render_batch(get_renderer(base_id), states, size)
