"""The sweep's folder layout and its cache: where each result lies, the settings that shaped it
and their hash, and which cached results a run may reuse.

Folder layout (owned by :mod:`ccmbrl.sweep`; :mod:`ccmbrl.report` never reads it)::

    OUT/config.json            the run's settings and their hash
    OUT/cells/beta<β>_seed<s>.json   one result row, with its settings and wall times
    OUT/data/{train,eval}_seed<s>/   datasets (+ .settings.json beside them)
    OUT/models/seed<s>/base.pt, beta<β>.pt   models (+ base.json: the base model's settings;
                               ``finetune`` and ``refit`` share the base: both train it at β = 0
                               with the model's recipe)
    OUT/runs/<name>/           TensorBoard runs (SB3 logger; train/* and eval/* on one step axis)
    OUT/oracle.json            the StateOracle reference, with its settings
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ccmbrl.sweep.config import SweepConfig

__all__ = ["CacheMismatchError", "cell_settings", "load_cells", "settings_hash"]


class CacheMismatchError(ValueError):
    """A sweep folder holds results computed with other settings than the ones asked for."""


def _tag(beta: float) -> str:
    return f"beta{beta:g}"


def _version() -> str:
    from ccmbrl import __version__

    return __version__


def _jsonable(settings: dict[str, Any]) -> dict[str, Any]:
    """The settings as they read back from JSON (tuples become lists), so stored ones compare."""
    return json.loads(json.dumps(settings, default=str))


#: Settings added to :class:`SweepConfig` after caches were written, with the value every older
#: result was computed with: at that value they are left out of the recorded settings, so the
#: results of older sweeps stay valid (a setting that differs from it is recorded and compared).
_LATER_DEFAULTS: dict[str, Any] = {"objective": "quadratic"}


def _env_kwargs(cfg: SweepConfig) -> dict[str, Any]:
    """The env's keyword arguments as the cache records them: with the pixel env's registered
    stack depth where it is not two. Every result before deeper stacks existed had two, so
    those keep their hashes, and a model trained on two frames is never reused for five."""
    import gymnasium as gym

    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)

    kwargs = dict(cfg.env_kwargs)
    if "frames" not in kwargs and cfg.env_id in gym.registry:
        frames = gym.spec(cfg.env_id).kwargs.get("frames", 2)
        if frames != 2:
            kwargs["frames"] = frames
    return kwargs


def _config_dict(cfg: SweepConfig) -> dict[str, Any]:
    """The config's fields, less those of :data:`_LATER_DEFAULTS` at their old value, with the
    env's keyword arguments of :func:`_env_kwargs`."""
    d = {**dataclasses.asdict(cfg), "env_kwargs": _env_kwargs(cfg)}
    return {k: v for k, v in d.items() if not (k in _LATER_DEFAULTS and v == _LATER_DEFAULTS[k])}


def settings_hash(settings: dict[str, Any]) -> str:
    """A short, stable hash of JSON-able settings (key order does not matter).

    :param settings: the settings
    :return: 16 hex digits of their SHA-256
    """
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cell_settings(cfg: SweepConfig, protocol: str, beta: float, seed: int) -> dict[str, Any]:
    """Every setting that shapes the result of one (β, seed) cell: the whole config, the protocol,
    β, the seed and the ccmbrl version.

    :param cfg: the sweep config
    :param protocol: ``"finetune"``, ``"scratch"`` or ``"refit"``
    :param beta: the cell's β
    :param seed: the cell's seed
    :return: JSON-able settings
    """
    return _jsonable(
        {
            "ccmbrl": _version(),
            "protocol": protocol,
            **_config_dict(cfg),
            "beta": float(beta),
            "seed": int(seed),
        }
    )


def _data_settings(cfg: SweepConfig, seed: int, split: str) -> dict[str, Any]:
    size = "n_train" if split == "train" else "n_eval_data"  # named as in SweepConfig
    return _jsonable(
        {
            "ccmbrl": _version(),
            "env_id": cfg.env_id,
            "env_kwargs": _env_kwargs(cfg),
            size: int(getattr(cfg, size)),
            "sampler": "uniform",
            "split": split,
            "seed": int(seed),
        }
    )


def _base_settings(cfg: SweepConfig, seed: int) -> dict[str, Any]:
    keys = ("env_id", "model", "model_kwargs", "n_train", "epochs_base", "batch_size", "lr",
            "loss_kwargs")  # fmt: skip
    settings = {k: getattr(cfg, k) for k in keys}
    return _jsonable(
        {"ccmbrl": _version(), **settings, "env_kwargs": _env_kwargs(cfg), "seed": int(seed)}
    )


#: The settings that decide how a model is scored (not how it was trained): what the oracle
#: reference and :func:`ccmbrl.sweep.rescore` are cached by, and all that ``rescore`` may change.
EVAL_SETTINGS = ("planner", "planner_kwargs", "eval_protocol", "n_starts", "eval_steps",
                 "state_Q", "state_R", "objective")  # fmt: skip


def _oracle_settings(cfg: SweepConfig, seed: int) -> dict[str, Any]:
    keys = ("env_id", "env_kwargs", *EVAL_SETTINGS)
    config = _config_dict(cfg)
    return _jsonable(
        {"ccmbrl": _version(), **{k: config[k] for k in keys if k in config}, "seed": int(seed)}
    )


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _cell_path(out: Path, beta: float, seed: int) -> Path:
    return out / "cells" / f"{_tag(beta)}_seed{seed}.json"


def _data_path(out: Path, seed: int, split: str) -> Path:
    return out / "data" / f"{split}_seed{seed}"


def _data_meta(out: Path, seed: int, split: str) -> Path:
    return out / "data" / f"{split}_seed{seed}.settings.json"


def _model_path(out: Path, seed: int, name: str) -> Path:
    return out / "models" / f"seed{seed}" / f"{name}.pt"


def _base_meta(out: Path, seed: int) -> Path:
    return out / "models" / f"seed{seed}" / "base.json"


def _run_dir(out: Path, name: str) -> Path:
    return out / "runs" / name


@dataclass
class _Cached:
    """One cached artifact: what it is, where it lies, what it was computed with."""

    kind: str  # "cell", "dataset", "base model", "oracle"
    name: str
    paths: list[Path]
    stored: dict | None  # the settings it records (None: none recorded)
    wanted: dict


def _differences(stored: dict | None, wanted: dict) -> list[str]:
    if stored is None:
        return ["no recorded settings (written by an older ccmbrl)"]
    keys = sorted(set(stored) | set(wanted))
    return [
        f"{k}: {json.dumps(stored.get(k))} → {json.dumps(wanted.get(k))}"
        for k in keys
        if stored.get(k) != wanted.get(k)
    ]


def _remove(paths: Sequence[Path]) -> None:
    for p in paths:
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def load_cells(out: str | os.PathLike) -> list[dict]:
    """All finished (β, seed) rows of a sweep folder, sorted by β then seed.

    :param out: the sweep's output folder
    :return: rows (each with the ``settings`` it was computed with, where recorded)
    """
    rows = []
    for p in sorted((Path(out) / "cells").glob("*.json")):
        row = _read_json(p)
        if row is not None:
            rows.append(row)
    return sorted(rows, key=lambda r: (r["beta"], r["seed"]))


def _cached(cfg: SweepConfig, out: Path, protocol: str, cells, seeds, oracle: bool) -> list:
    """Every artifact of ``out`` this run would reuse, with the settings it records."""
    found: list[_Cached] = []
    for s in seeds:
        for split in ("train", "eval"):
            path, meta = _data_path(out, s, split), _data_meta(out, s, split)
            if path.exists():
                stored = (_read_json(meta) or {}).get("settings")
                wanted = _data_settings(cfg, s, split)
                found.append(_Cached("dataset", f"{split}_seed{s}", [path, meta], stored, wanted))
        base = _model_path(out, s, "base")
        if protocol in ("finetune", "refit") and base.exists():
            stored = (_read_json(_base_meta(out, s)) or {}).get("settings")
            found.append(_Cached("base model", f"seed{s}", [base, _base_meta(out, s),
                                 _run_dir(out, f"base_seed{s}")], stored,
                                 _base_settings(cfg, s)))  # fmt: skip
    for b, s in cells:
        path = _cell_path(out, b, s)
        row = _read_json(path) if path.exists() else None
        if row is not None:
            paths = [path, _model_path(out, s, _tag(b)), _run_dir(out, f"{_tag(b)}_seed{s}")]
            wanted = cell_settings(cfg, protocol, b, s)
            found.append(_Cached("cell", path.stem, paths, row.get("settings"), wanted))
    if oracle and (out / "oracle.json").exists():
        stored = (_read_json(out / "oracle.json") or {}).get("settings")
        wanted = _oracle_settings(cfg, seeds[0])
        found.append(_Cached("oracle", "oracle", [out / "oracle.json"], stored, wanted))
    return found


def _mismatch_message(out: Path, stale: list[_Cached]) -> str:
    diffs: dict[str, None] = {}
    for c in stale:
        for d in _differences(c.stored, c.wanted):
            diffs.setdefault(d)
    kinds: dict[str, list[str]] = {}
    for c in stale:
        kinds.setdefault(c.kind, []).append(c.name)
    where = "; ".join(f"{k}: {', '.join(v)}" for k, v in kinds.items())
    return (
        f"{out} holds results computed with other settings ({where}); differing settings: "
        f"{'; '.join(diffs)}. Rerun with --fresh (fresh=True) to recompute them, or choose "
        "another --out folder"
    )
