"""The drawing primitives of the fast renderers: fixed-point cv2 coordinates, the canvas that
maps Gymnasium's screen units to target pixels, local polygons (discs, capsules, rectangles) and
their placement by angle and offset, for a batch of states (NumPy) or one state (plain floats, the
same floating-point operations in the same order, so both paths draw identical images)."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any

import cv2
import numpy as np

# Fixed-point sub-pixel precision of the cv2 drawing calls (coordinates carry 4 fractional bits).
_SHIFT = 4
_ONE = 1 << _SHIFT
_LINE = cv2.LINE_8  # moving parts are supersampled, so plain fills are anti-aliased by the resize
_ARC = 6  # segments per half circle of a rounded rod end
_DISC = 8  # vertices of a disc (joints, wheels, axles are a few pixels wide at most)

# Math for one state given as floats. cos/sin go through NumPy so they round exactly like the
# batched path (NumPy's SIMD cos/sin may differ from libm's in the last bit).
_SCALAR = SimpleNamespace(
    cos=lambda v: float(np.cos(v)), sin=lambda v: float(np.sin(v)), trunc=math.trunc
)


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
        sx, sy = self.w / self.native_w, self.h / self.native_h
        # u = X * ax + bx, v = Y * ay + by in fixed point (pixel centres at integers)
        self.ax, self.bx = sx * _ONE, -0.5 * _ONE
        self.ay, self.by = -sy * _ONE, (self.native_h * sy - 0.5) * _ONE
        self.placed: dict[tuple, np.ndarray] = {}  # cache of unrotated parts at fixed places

    def points(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fixed-point cv2 coordinates of screen points (any leading shape, last two: x, y)."""
        x, y = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(y, np.float64))
        out = np.empty((*x.shape, 2), dtype=np.int32)
        out[..., 0] = np.rint(x * self.ax + self.bx)
        out[..., 1] = np.rint(y * self.ay + self.by)
        return out


@functools.lru_cache(maxsize=64)
def _disc(r: float) -> np.ndarray:
    """A circle of radius ``r`` around (0, 0) as a local (_DISC, 2) polygon."""
    phi = np.linspace(0.0, 2 * np.pi, _DISC, endpoint=False)
    return np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)


@functools.lru_cache(maxsize=64)
def _capsule(length: float, half_width: float) -> np.ndarray:
    """A rod from (0, 0) to (length, 0) with round ends, as a local (2·_ARC + 2, 2) polygon."""
    tip = np.linspace(-np.pi / 2, np.pi / 2, _ARC + 1)
    base = tip + np.pi
    x = np.concatenate([length + half_width * np.cos(tip), half_width * np.cos(base)])
    y = np.concatenate([half_width * np.sin(tip), half_width * np.sin(base)])
    return np.stack([x, y], axis=1)


@functools.lru_cache(maxsize=64)
def _rect(l: float, r: float, t: float, b: float) -> np.ndarray:  # noqa: E741  (Gymnasium names)
    """Gymnasium's ``(l, b), (l, t), (r, t), (r, b)`` rectangle as a local (4, 2) polygon."""
    return np.array([(l, b), (l, t), (r, t), (r, b)], dtype=np.float64)


# A moving part: (local polygon (K, 2), angle or None, x offset, y offset, grey level); angle and
# offsets are (N,) arrays in the batched path and floats in the single-state path.
Part = tuple[np.ndarray, Any, Any, Any, int]


def _place_batch(cv: _Canvas, part: Part, n: int) -> np.ndarray:
    """Fixed-point vertices (N, K, 2) of a part for a batch of states."""
    local, angle, tx, ty, _ = part
    lx, ly = local[None, :, 0], local[None, :, 1]
    tx = np.broadcast_to(np.asarray(tx, np.float64), (n,))[:, None]
    ty = np.broadcast_to(np.asarray(ty, np.float64), (n,))[:, None]
    if angle is None:
        x, y = lx + tx, ly + ty
    else:
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        x, y = c * lx - s * ly + tx, s * lx + c * ly + ty
    out = np.empty((n, local.shape[0], 2), dtype=np.int32)
    out[..., 0] = np.rint(x * cv.ax + cv.bx)
    out[..., 1] = np.rint(y * cv.ay + cv.by)
    return out


def _place_one(cv: _Canvas, part: Part) -> np.ndarray:
    """Fixed-point vertices (K, 2) of a part for one state (same operations as the batch)."""
    local, angle, tx, ty, _ = part
    ax, bx, ay, by = cv.ax, cv.bx, cv.ay, cv.by
    pts = []
    if angle is None:
        # Parts at whole-pixel screen places (axles, joints, wheels) recur: place each once.
        key = (id(local), tx, ty) if float(tx).is_integer() and float(ty).is_integer() else None
        if key in cv.placed:
            return cv.placed[key]
        for lx, ly in local.tolist():
            pts.append((round((lx + tx) * ax + bx), round((ly + ty) * ay + by)))
        if key is not None and len(cv.placed) < 4096:
            cv.placed[key] = np.array(pts, dtype=np.int32)
            return cv.placed[key]
    else:
        c, s = _SCALAR.cos(angle), _SCALAR.sin(angle)
        for lx, ly in local.tolist():
            x, y = c * lx - s * ly + tx, s * lx + c * ly + ty
            pts.append((round(x * ax + bx), round(y * ay + by)))
    return np.array(pts, dtype=np.int32)
