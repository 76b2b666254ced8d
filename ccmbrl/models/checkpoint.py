"""The world-model file of :meth:`WorldModel.save <ccmbrl.models.WorldModel.save>`: one torch
file of tensors and plain values (class name, config and ``trained_on`` as JSON, the state dict, a
BLAKE2b checksum), written atomically and read back without unpickling any object.

The same bytes can be written to and read from an open binary file instead of a path: an agent
zip holds its world model as such a member (``world_model.pt``), so there is one checkpoint
format. A file object is named in messages by its ``name`` attribute."""

from __future__ import annotations

import errno
import json
import os
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import torch
from torch import nn

from ccmbrl._atomic import DIGEST, atomic_open, payload_digest

_FORMAT = "ccmbrl.world_model/1"


def _checkpoint_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path if path.suffix else path.with_suffix(".pt")


def _is_agent_zip(path: Path) -> bool:
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
    except (zipfile.BadZipFile, NotImplementedError, OSError, ValueError, EOFError):
        return False  # not a readable zip (NotImplementedError: a damaged compression method)
    return "data" in names and "policy.pth" in names


def _is_file_object(path: Any) -> bool:
    return hasattr(path, "read") or hasattr(path, "write")


def read_checkpoint(path: str | os.PathLike | IO[bytes]) -> tuple[Path, dict[str, Any]]:
    """Read and verify a file written by :meth:`WorldModel.save`, without unpickling objects.

    :param path: the file (``.pt`` is tried when ``path`` has no suffix and does not exist), or
        an open, seekable binary file holding one (e.g. an agent zip's ``world_model.pt``)
    :return: ``(path, payload)``; the payload's checksum (when it has one) is verified; for a
        file object, ``path`` is its ``name`` (what messages call it)
    """
    source: Any = path
    if _is_file_object(path):
        path = Path(str(getattr(path, "name", "<world-model stream>")))
    else:
        path = source = Path(path)
        if not path.exists():
            path = source = _checkpoint_path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"no saved world model at {str(path)!r}: pass a path from save()"
            )
        if _is_agent_zip(path):
            raise ValueError(
                f"{str(path)!r} is an agent zip (MPCAgent.save / SB3), not a world-model file: "
                "load it with MPCAgent.load(path) and use agent.world_model, or pass a file from "
                "WorldModel.save"
            )
    try:
        payload = torch.load(source, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "unsupported global" not in str(e).lower():  # not a pickled object: garbage
            raise ValueError(
                f"{str(path)!r} is not a readable world-model file (not a torch file, or damaged): "
                "pass a file written by WorldModel.save"
            ) from None
        # (torch's message suggests weights_only=False: that would run code from the file)
        raise ValueError(
            f"{str(path)!r} is not a ccmbrl world-model file: it holds Python objects other than "
            "tensors and plain values, which ccmbrl never unpickles; pass a file written by "
            "WorldModel.save"
        ) from None
    except Exception as e:  # torch's zip reader, truncated files, …
        detail = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        if "weights_only" in detail:
            detail = type(e).__name__
        raise ValueError(
            f"{str(path)!r} is not a readable world-model file ({detail}): it is damaged, "
            "truncated or of another format; pass a file written by WorldModel.save"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise ValueError(
            f"{str(path)!r} is not a ccmbrl world-model file written by save() (a torch file of "
            "another kind): pass a file written by WorldModel.save"
        )
    missing = [k for k in ("class", "config", "state_dict") if k not in payload]
    if missing or not isinstance(payload["state_dict"], dict):
        raise ValueError(f"{str(path)!r} lacks {missing or ['state_dict']}: save the model again")
    checksum = payload.pop("checksum", None)
    if checksum is not None:  # files from before checksums load unverified
        algo, _, want = str(checksum).partition(":")
        got = payload_digest(payload) if algo == DIGEST else None
        if got != want:
            raise ValueError(
                f"{str(path)!r} fails its checksum ({algo} of the stored weights and settings "
                "differs): the file was modified or damaged; save or copy it again"
            )
    return path, payload


def _payload(
    model: nn.Module, name: str, training_state: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The checkpoint's content: class name, config, ``trained_on``, weights, checksum."""
    payload: dict[str, Any] = {
        "format": _FORMAT,
        "class": name,
        "config": json.dumps(model.config()),
        "trained_on": json.dumps(getattr(model, "trained_on", None)),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    if training_state is not None:
        payload["training_state"] = dict(training_state)
    payload["checksum"] = f"{DIGEST}:{payload_digest(payload)}"
    return payload


def write_checkpoint(
    path: str | os.PathLike | IO[bytes],
    model: nn.Module,
    name: str,
    training_state: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``model`` (registered as ``name``) to one file, atomically; see
    :meth:`WorldModel.save <ccmbrl.models.WorldModel.save>`.

    :param path: destination file (``.pt`` added when it has no suffix), or an open binary file
        to write the same bytes into (its owner makes that write atomic, e.g. an agent zip)
    :param model: the world model
    :param name: its registry name, which :meth:`WorldModel.load` rebuilds it from
    :param training_state: tensors and plain values to resume training from
    :return: the path written (for a file object, its ``name``)
    """
    payload = _payload(model, name, training_state)
    if _is_file_object(path):
        torch.save(payload, path)
        return Path(str(getattr(path, "name", "<world-model stream>")))
    path = _checkpoint_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_open(path, "wb") as f:
            torch.save(payload, f)
    except (OSError, RuntimeError) as e:
        # torch's zip writer turns a failed write (a full disk) into
        # "RuntimeError: [enforce fail at inline_container.cc] unexpected pos"; the OSError
        # behind it is the exception's context
        cause = e if isinstance(e, OSError) else e.__context__
        if not isinstance(cause, OSError):
            raise
        code = cause.errno
        what = os.strerror(code) if code else str(cause)
        hint = "free some space" if code in (errno.ENOSPC, errno.EDQUOT) else "check the folder"
        message = (
            f"could not write the world model to {str(path)!r} ({what}): {hint} and save again; "
            "the previous file there (if any) is intact, and no partial file was left"
        )
        raise (OSError(code, message) if code else OSError(message)) from e
    return path
