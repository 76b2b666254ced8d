"""Argument checks of the ``ccmbrl`` command: input a user can fix becomes a one-line
:class:`CLIError` (exit code 2), never a traceback."""

from __future__ import annotations

import argparse
import difflib
import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any


class CLIError(Exception):
    """An error in the user's input: printed as one line, exit code 2."""


# -- argument checks ---------------------------------------------------------------------------
def check_env_id(env_id: str) -> str:
    """The env id if Gymnasium knows it, else a :class:`CLIError` naming close matches.

    :param env_id: e.g. ``"ccmbrl/PixelPendulum-v1"``
    :return: the id
    """
    import gymnasium as gym

    import ccmbrl  # noqa: F401  (registers the ccmbrl/ ids)

    if env_id in gym.registry:
        return env_id
    close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.5)
    pixel = sorted(k for k in gym.registry if k.startswith("ccmbrl/"))
    hint = f" (closest registered ids: {', '.join(close)})" if close else ""
    raise CLIError(f"unknown env id {env_id!r}: use a pixel env, one of {', '.join(pixel)}{hint}")


def check_out_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` if needed and check that files can be written in it.

    :param path: output folder
    :return: the folder
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".ccmbrl-write-test-")
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        raise CLIError(
            f"cannot write to --out {str(path)!r} ({err.strerror or err}): pick a writable folder"
        ) from None
    return path


def check_out_file(path: str | os.PathLike) -> Path:
    """Check that the folder of an output file is writable (created if needed).

    :param path: output file
    :return: the path
    """
    path = Path(path)
    check_out_dir(path.parent if str(path.parent) else Path("."))
    return path


def check_positive(args: argparse.Namespace, *names: str) -> None:
    """Refuse ``--flag 0`` (or negative) for count flags whose ``None`` means "the default".

    :param args: parsed arguments
    :param names: attribute names, e.g. ``"horizon"`` for ``--horizon``
    """
    for name in names:
        value = getattr(args, name, None)
        if value is not None and value < 1:
            flag = "--" + name.replace("_", "-")
            raise CLIError(f"{flag} {value} must be at least 1 (leave {flag} out for the default)")


def load_model_arg(path: str, flag: str) -> Any:
    """A saved world model for ``--model`` / ``--init-from``, or a one-line :class:`CLIError`.

    :param path: the file given
    :param flag: the flag, for the message
    :return: the model (eval mode)
    """
    from ccmbrl.models import WorldModel

    if not Path(path).exists():
        raise CLIError(f"{flag} {path!r} does not exist: train one with `ccmbrl train`")
    try:
        return WorldModel.load(path).eval()
    except (ValueError, TypeError, FileNotFoundError) as err:
        raise CLIError(f"{flag} {path!r}: {err}") from None


def parse_kwargs(items: Sequence[str], example: str = "--env-kwarg dt=0.1") -> dict[str, Any]:
    """``["dt=0.1", ...]`` → ``{"dt": 0.1}`` (values parsed as JSON, else kept as strings).

    :param items: ``KEY=VALUE`` strings
    :param example: the flag and a value, for the error message
    :return: keyword arguments
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise CLIError(f"{item!r} is not KEY=VALUE: write e.g. {example}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def parse_env_kwargs(items: Sequence[str] | None, env_id: str) -> dict[str, Any]:
    """``--env-kwarg`` items as ``gym.make`` arguments (see :func:`parse_kwargs`).

    Without items, the env's sweep preset settings (empty when it has none).

    :param items: ``KEY=VALUE`` strings
    :param env_id: env id, for the preset default
    :return: keyword arguments for ``gym.make``
    """
    from ccmbrl.sweep import PRESETS

    if items is None:
        preset = PRESETS.get(env_id)
        return dict(preset.env_kwargs) if preset else {}
    return parse_kwargs(items)


def _betas(text: str) -> list[float]:
    from ccmbrl.sweep import parse_betas

    try:
        return parse_betas(text)
    except ValueError as err:
        raise CLIError(f"--betas {text!r}: {err}") from None


def _make_env(env_id: str, items: Sequence[str] | None):
    """The env for ``--env`` and its ``--env-kwarg`` items (see :func:`parse_env_kwargs`)."""
    import gymnasium as gym

    env_kwargs = parse_env_kwargs(items, env_id)
    try:
        return gym.make(env_id, **env_kwargs)
    except TypeError as err:
        raise CLIError(f"{env_id} does not take {sorted(env_kwargs)}: {err}") from None
