"""Gymnasium spaces <-> JSON, so dataset headers, checkpoints and agent zips need no pickling."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np


def _num(x: float) -> float | str:
    return float(x) if math.isfinite(x) else str(float(x))  # "inf", "-inf", "nan" as strings


def _array_json(a: np.ndarray) -> Any:
    flat = a.reshape(-1)
    if flat.size and np.all(flat == flat[0]):
        return _num(flat[0].item())  # a constant bound is stored once
    return [_num(v) for v in flat.tolist()]


def space_to_json(space: gym.Space) -> dict[str, Any]:
    """A JSON-able description of a Box, Discrete, MultiDiscrete, MultiBinary, Tuple or Dict space.

    :param space: the gymnasium space
    :return: a dict of plain values (``space_from_json`` rebuilds the space)
    """
    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": np.dtype(space.dtype).name,
            "low": _array_json(space.low),
            "high": _array_json(space.high),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist()}
    if isinstance(space, gym.spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_json(s) for s in space.spaces]}
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_json(s) for k, s in space.spaces.items()}}
    raise TypeError(
        f"cannot serialise space {space!r}: use Box, Discrete, MultiDiscrete, MultiBinary, "
        "Tuple or Dict spaces"
    )


def space_from_json(data: dict[str, Any]) -> gym.Space:
    """Rebuild a space written by :func:`space_to_json`.

    :param data: the JSON description
    :return: the gymnasium space
    """
    kind = data.get("type") if isinstance(data, dict) else None
    if kind == "Box":
        shape, dtype = tuple(data["shape"]), np.dtype(data["dtype"])

        def bound(v: Any) -> np.ndarray:
            vals = np.asarray(v if isinstance(v, list) else [v], dtype=object)
            arr = np.array([float(x) for x in vals.reshape(-1)], dtype=np.float64)
            return np.broadcast_to(arr, shape) if arr.size == 1 else arr.reshape(shape)

        return gym.spaces.Box(
            bound(data["low"]).astype(dtype),
            bound(data["high"]).astype(dtype),
            shape=shape,
            dtype=dtype,
        )
    if kind == "Discrete":
        return gym.spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
    if kind == "MultiDiscrete":
        return gym.spaces.MultiDiscrete(data["nvec"])
    if kind == "MultiBinary":
        return gym.spaces.MultiBinary(data["n"])
    if kind == "Tuple":
        return gym.spaces.Tuple([space_from_json(s) for s in data["spaces"]])
    if kind == "Dict":
        return gym.spaces.Dict({k: space_from_json(s) for k, s in data["spaces"].items()})
    raise ValueError(f"unknown space description {data!r}: expected one written by space_to_json")
