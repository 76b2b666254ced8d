"""Fast OpenCV renderers that draw the classic-control scenes straight from the true state.

Each renderer reproduces the geometry of Gymnasium's own pygame picture (same screen layout,
same grey levels after Gymnasium's ``GrayscaleObservation``), mapped onto the target size the way
``ResizeObservation`` would squash the full-size frame, but it draws only the small target image:
static parts (tracks, hills, flags) are rendered once per size at full resolution and area-resized,
moving parts are drawn anti-aliased with sub-pixel precision. No control arrow is drawn for
Pendulum (it depends on the last action, not on the state).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence

import cv2
import numpy as np

# Fixed-point sub-pixel precision of the cv2 drawing calls (coordinates carry 4 fractional bits).
_SHIFT = 4
_ONE = 1 << _SHIFT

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


def _check_size(size: Sequence[int]) -> tuple[int, int]:
    """Validate an image size ``(H, W)``."""
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size={size!r} is not an (H, W) pair: pass e.g. size=(48, 48)") from None
    if h <= 0 or w <= 0:
        raise ValueError(f"size={tuple(size)!r} must be positive: pass e.g. size=(48, 48)")
    return h, w


class _Canvas:
    """Maps Gymnasium screen coordinates (y up, before its vertical flip) to target pixels."""

    def __init__(self, native: tuple[int, int], size: tuple[int, int]) -> None:
        self.native_w, self.native_h = native
        self.h, self.w = size
        self.sx = self.w / self.native_w
        self.sy = self.h / self.native_h

    def points(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fixed-point cv2 coordinates of screen points (any leading shape, last two: x, y)."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        u = x * self.sx - 0.5
        v = (self.native_h - y) * self.sy - 0.5
        return np.rint(np.stack([u, v], axis=-1) * _ONE).astype(np.int32)


_LINE = cv2.LINE_8  # moving parts are supersampled, so plain fills are anti-aliased by the resize
_ARC = 8  # vertices per half circle of a disc or a rounded rod end


def _fill(img: np.ndarray, poly: np.ndarray, color: int) -> None:
    """Fill one convex polygon given as a fixed-point int32 (K, 2) array."""
    cv2.fillConvexPoly(img, poly, color, _LINE, _SHIFT)


def _disc(cx: np.ndarray, cy: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """A circle of radius ``r`` around per-state centres as a (N, 2·_ARC) polygon (screen units)."""
    phi = np.linspace(0.0, 2 * np.pi, 2 * _ARC, endpoint=False)
    cx, cy = np.broadcast_arrays(np.atleast_1d(cx), np.atleast_1d(cy))
    return cx[:, None] + r * np.cos(phi), cy[:, None] + r * np.sin(phi)


def _capsule(length: float, half_width: float) -> np.ndarray:
    """A rod from (0, 0) to (length, 0) with round ends, as a local (2·_ARC + 2, 2) polygon."""
    tip = np.linspace(-np.pi / 2, np.pi / 2, _ARC + 1)
    base = tip + np.pi
    x = np.concatenate([length + half_width * np.cos(tip), half_width * np.cos(base)])
    y = np.concatenate([half_width * np.sin(tip), half_width * np.sin(base)])
    return np.stack([x, y], axis=1)


def _rect(l: float, r: float, t: float, b: float) -> np.ndarray:  # noqa: E741  (Gymnasium names)
    """Corners of Gymnasium's ``(l, b), (l, t), (r, t), (r, b)`` rectangle, shape (4, 2)."""
    return np.array([(l, b), (l, t), (r, t), (r, b)], dtype=np.float64)


def _rotate(corners: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate (K, 2) local corners by per-state angles (N,) like ``Vector2.rotate_rad``."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    x = c * corners[None, :, 0] - s * corners[None, :, 1]
    y = s * corners[None, :, 0] + c * corners[None, :, 1]
    return x, y


class Renderer:
    """Base class: ``renderer(state, size) -> uint8 (H, W)`` and a batched :meth:`render_batch`.

    Moving parts are filled at ``supersample``× the target size and area-averaged down (one
    ``cv2.resize`` over a whole stacked chunk), which anti-aliases them like Gymnasium's own
    full-size-then-resize picture. Subclasses set ``native`` (Gymnasium's screen ``(width,
    height)``) and ``state_dim``, implement :meth:`_draw` (the moving parts of a batch of states),
    and optionally :meth:`_draw_static` (fixed parts under them) and :meth:`_draw_overlay` (fixed
    parts Gymnasium draws on top of them); fixed parts are drawn once per size at full resolution.

    :param supersample: drawing resolution factor for the moving parts (1 = draw at target size)
    """

    native: tuple[int, int] = (500, 500)
    state_dim: int = 0
    _chunk = 512  # images per stacked resize: bounds the scratch canvas to a few MB

    def __init__(self, supersample: int = 2) -> None:
        if int(supersample) < 1:
            raise ValueError(f"supersample={supersample!r} must be >= 1: pass e.g. supersample=2")
        self.supersample = int(supersample)

    def __call__(self, state: np.ndarray, size: Sequence[int]) -> np.ndarray:
        """Render one state.

        :param state: the env's true state, shape ``(state_dim,)``
        :param size: output ``(H, W)``
        :return: uint8 grayscale image ``(H, W)``
        """
        return self.render_batch(np.asarray(state, dtype=np.float64)[None], size)[0]

    def render_batch(self, states: np.ndarray, size: Sequence[int]) -> np.ndarray:
        """Render many states at once.

        :param states: true states, shape ``(N, state_dim)``
        :param size: output ``(H, W)``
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
        cv = _Canvas(self.native, (k * h, k * w))
        background = self._layer(k * h, k * w, "static")
        alpha, value = self._overlay(h, w)
        out = np.empty((len(states), h, w), dtype=np.uint8)
        for start in range(0, len(states), self._chunk):
            chunk = states[start : start + self._chunk]
            canvas = np.empty((len(chunk), k * h, k * w), dtype=np.uint8)
            canvas[:] = background
            self._draw(canvas, chunk, cv)
            if k == 1:
                small = canvas
            else:  # one area-resize of the stacked chunk: factor k is exact, so images never mix
                stacked = canvas.reshape(len(chunk) * k * h, k * w)
                small = cv2.resize(stacked, (w, len(chunk) * h), interpolation=cv2.INTER_AREA)
                small = small.reshape(len(chunk), h, w)
            out[start : start + len(chunk)] = small
        if alpha is not None:  # blend only the few pixels the fixed foreground touches
            rows, cols, a = alpha
            covered = out[:, rows, cols].astype(np.float32)
            out[:, rows, cols] = (covered * (1.0 - a) + value * a + 0.5).astype(np.uint8)
        return out

    @functools.lru_cache(maxsize=32)  # noqa: B019  (a handful of sizes per renderer instance)
    def _layer(self, h: int, w: int, which: str) -> np.ndarray:
        """A fixed layer at full resolution, area-resized to ``(h, w)``."""
        full = np.full((self.native[1], self.native[0]), _WHITE, dtype=np.uint8)
        native_canvas = _Canvas(self.native, (self.native[1], self.native[0]))
        (self._draw_static if which == "static" else self._draw_overlay)(full, native_canvas)
        if (h, w) == full.shape:
            return full
        return cv2.resize(full, (w, h), interpolation=cv2.INTER_AREA)

    @functools.lru_cache(maxsize=32)  # noqa: B019
    def _overlay(self, h: int, w: int) -> tuple[tuple | None, float]:
        """Pixels ``(rows, cols, alpha)`` the fixed foreground covers, and its grey level."""
        layer = self._layer(h, w, "overlay")
        rows, cols = np.nonzero(layer < _WHITE)
        if len(rows) == 0:
            return None, 0.0
        return (rows, cols, (_WHITE - layer[rows, cols].astype(np.float32)) / _WHITE), float(_BLACK)

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        """Draw the fixed parts under the moving ones (default: nothing)."""

    def _draw_overlay(self, img: np.ndarray, cv: _Canvas) -> None:
        """Draw the fixed black parts over the moving ones (default: nothing)."""

    def _draw(self, out: np.ndarray, states: np.ndarray, cv: _Canvas) -> None:
        raise NotImplementedError


class PendulumRenderer(Renderer):
    """Pendulum-v1: pivot at the centre, θ = 0 up, positive θ counter-clockwise (as Gymnasium)."""

    native = (500, 500)
    state_dim = 2

    def _draw(self, out: np.ndarray, states: np.ndarray, cv: _Canvas) -> None:
        scale, offset = 500 / 4.4, 500 // 2
        # Gymnasium: a rod of length 1 and width 0.2 with round ends, rotated by θ + π/2
        rx, ry = _rotate(_capsule(1.0 * scale, 0.1 * scale), states[:, 0] + np.pi / 2)
        rods = cv.points(rx + offset, ry + offset)
        for img, rod in zip(out, rods):
            _fill(img, rod, _PENDULUM_ROD)

    def _draw_overlay(self, img: np.ndarray, cv: _Canvas) -> None:
        scale = 500 / 4.4  # the black axle, drawn over the rod
        _fill(img, cv.points(*_disc(250.0, 250.0, int(0.05 * scale)))[0], _BLACK)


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

    def _draw_overlay(self, img: np.ndarray, cv: _Canvas) -> None:
        img[cv.native_h - 100] = _BLACK  # the track at carty = 100, drawn last by Gymnasium

    def _draw(self, out: np.ndarray, states: np.ndarray, cv: _Canvas) -> None:
        scale = 600 / (2 * self.x_threshold)
        polelen, polewidth = scale * 2 * self.pole_length, 10.0
        cartx = states[:, 0] * scale + 600 / 2.0
        carty, axleoffset = 100.0, 30.0 / 4.0
        cart = _rect(-25, 25, 15, -15)
        carts = cv.points(cart[None, :, 0] + cartx[:, None], cart[None, :, 1] + carty)
        pole = _rect(-polewidth / 2, polewidth / 2, polelen - polewidth / 2, -polewidth / 2)
        px, py = _rotate(pole, -states[:, 2])
        poles = cv.points(px + cartx[:, None], py + carty + axleoffset)
        axles = cv.points(*_disc(np.trunc(cartx), np.trunc(carty + axleoffset), polewidth // 2))
        for img, c, p, a in zip(out, carts, poles, axles):
            _fill(img, c, _BLACK)
            _fill(img, p, _POLE)
            _fill(img, a, _AXLE)


class AcrobotRenderer(Renderer):
    """Acrobot-v1: fixed joint at the centre, both links hanging down at θ1 = θ2 = 0."""

    native = (500, 500)
    state_dim = 4

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        scale = 500 / 4.4
        y = int(round(cv.native_h - (1 * scale + 250)))  # the goal line, one link above the joint
        img[y, int(-2.2 * scale + 250) : int(2.2 * scale + 250) + 1] = _BLACK

    def _draw(self, out: np.ndarray, states: np.ndarray, cv: _Canvas) -> None:
        scale, offset = 500 / 4.4, 250.0
        link = _rect(0, 1.0 * scale, 0.1 * scale, -0.1 * scale)
        # Gymnasium's elbow: (L1 sin θ1, -L1 cos θ1) · scale (its p1 with x and y swapped)
        ex = np.sin(states[:, 0]) * scale + offset
        ey = -np.cos(states[:, 0]) * scale + offset
        x1, y1 = _rotate(link, states[:, 0] - np.pi / 2)
        x2, y2 = _rotate(link, states[:, 0] + states[:, 1] - np.pi / 2)
        l1 = cv.points(x1 + offset, y1 + offset)
        l2 = cv.points(x2 + ex[:, None], y2 + ey[:, None])
        r = int(0.1 * scale)
        j1 = cv.points(*_disc(offset, offset, r))[0]
        j2 = cv.points(*_disc(np.trunc(ex), np.trunc(ey), r))
        for img, a, b, e in zip(out, l1, l2, j2):
            _fill(img, a, _LINK)
            _fill(img, j1, _JOINT)
            _fill(img, b, _LINK)
            _fill(img, e, _JOINT)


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

    @staticmethod
    def _height(x: np.ndarray | float) -> np.ndarray:
        return np.sin(3 * np.asarray(x)) * 0.45 + 0.55

    def _draw_static(self, img: np.ndarray, cv: _Canvas) -> None:
        xs = np.linspace(self.min_position, self.max_position, 100)
        pts = cv.points((xs - self.min_position) * self.scale, self._height(xs) * self.scale)
        cv2.polylines(img, [pts], False, _BLACK, 1, cv2.LINE_AA, _SHIFT)
        flagx = int((self.goal_position - self.min_position) * self.scale)
        flagy1 = int(self._height(self.goal_position) * self.scale)
        flagy2 = flagy1 + 50
        img[cv.native_h - flagy2 : cv.native_h - flagy1 + 1, flagx] = _BLACK
        tri_x = np.array([flagx, flagx, flagx + 25], dtype=np.float64)
        tri_y = np.array([flagy2, flagy2 - 10, flagy2 - 5], dtype=np.float64)
        cv2.fillPoly(img, [cv.points(tri_x, tri_y)], _FLAG, cv2.LINE_AA, _SHIFT)

    def _draw(self, out: np.ndarray, states: np.ndarray, cv: _Canvas) -> None:
        pos = states[:, 0]
        angle = np.cos(3 * pos)  # Gymnasium tilts the car by cos(3x) radians
        base_x = (pos - self.min_position) * self.scale
        base_y = 10 + self._height(pos) * self.scale
        cx, cy = _rotate(_rect(-20, 20, 20, 0), angle)
        cars = cv.points(cx + base_x[:, None], cy + base_y[:, None])
        wx, wy = _rotate(np.array([(10.0, 0.0), (-10.0, 0.0)]), angle)
        r = int(20 / 2.5)
        w1 = cv.points(*_disc(np.trunc(wx[:, 0] + base_x), np.trunc(wy[:, 0] + base_y), r))
        w2 = cv.points(*_disc(np.trunc(wx[:, 1] + base_x), np.trunc(wy[:, 1] + base_y), r))
        for img, c, a, b in zip(out, cars, w1, w2):
            _fill(img, c, _BLACK)
            _fill(img, a, _WHEEL)
            _fill(img, b, _WHEEL)


#: Fast renderers keyed by Gymnasium base id; each is ``renderer(state, size) -> uint8 (H, W)``.
RENDERERS: dict[str, Callable[..., np.ndarray]] = {
    "Pendulum-v1": PendulumRenderer(),
    "CartPole-v1": CartPoleRenderer(),
    "Acrobot-v1": AcrobotRenderer(),
    "MountainCar-v0": MountainCarRenderer(goal_position=0.5),
    "MountainCarContinuous-v0": MountainCarRenderer(goal_position=0.45),
}


def get_renderer(renderer: str | Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """Resolve a renderer given by base id (a key of :data:`RENDERERS`) or as a callable.

    :param renderer: a key of :data:`RENDERERS` or a callable ``(state, size) -> uint8 (H, W)``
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
    renderer: Callable[..., np.ndarray], states: np.ndarray, size: Sequence[int]
) -> np.ndarray:
    """Render ``(N, d)`` states with any renderer, using its batched path when it has one.

    :param renderer: a renderer callable (a :class:`Renderer` renders the batch in one call)
    :param states: true states, shape ``(N, d)``
    :param size: output ``(H, W)``
    :return: uint8 images ``(N, H, W)``
    """
    if isinstance(renderer, Renderer):
        return renderer.render_batch(states, size)
    h, w = _check_size(size)
    states = np.asarray(states, dtype=np.float64)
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
