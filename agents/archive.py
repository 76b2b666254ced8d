"""MPCAgent zips: :class:`AgentArchive`, what one holds and how it is written and read, with no
pickle in either direction unless asked.

A zip of this format (``ccmbrl.MPCAgent/3``) has SB3's members — ``data`` (JSON),
``policy.pth``, ``pytorch_variables.pth``, ``_stable_baselines3_version``, ``system_info.txt``
— plus ``world_model.pt``, the world model in its own checkpoint format
(:meth:`WorldModel.save <ccmbrl.models.WorldModel.save>`: class name, config, ``trained_on``,
weights, BLAKE2b checksum), so an agent's world model is stored the one way every world model
is. ``policy.pth`` holds the rest of the policy's state (the goal observation, the cost's
buffers). Where SB3 would cloudpickle an attribute into ``data`` (spaces, arrays, plugins,
deques) ``data`` holds a JSON form ``{":ccmbrl:": form}``; an attribute with none is refused
with the fix. Loss plugins are stored by their own ``config()`` (ccmbrl.losses.SerialisablePlugin,
ccmbrl.losses.register_plugin).

Reading never unpickles unless ``allow_pickle=True``: ``data`` is JSON, every ``.pth`` member is
read with ``torch.load(weights_only=True)`` and ``world_model.pt`` with
:meth:`WorldModel.load <ccmbrl.models.WorldModel.load>` (weights only, checksum verified).
Earlier layouts are read too: format 2 (the world model as the ``data`` entries
``world_model_class`` and ``world_model_config`` plus its weights inside ``policy.pth``),
format 1 (SB3's pickles plus a ``ccmbrl_agent.json`` member of JSON forms, read in place of
them) and, with ``allow_pickle=True``, zips of SB3's own ``save``.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import os
import zipfile
import zlib
from collections.abc import Collection
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.save_util import json_to_data
from stable_baselines3.common.utils import get_system_info

from ccmbrl._atomic import atomic_path
from ccmbrl.agents.policy import MPCPolicy
from ccmbrl.data import space_from_json, space_to_json
from ccmbrl.losses import plugin_from_spec, plugin_spec
from ccmbrl.models.base import MODELS, WorldModel

__all__ = [
    "FORMAT",
    "WORLD_MODEL_MEMBER",
    "AgentArchive",
    "check_agent_zip",
    "zip_path",
]

#: Key of a JSON form inside a ``data`` entry (SB3 uses ``":serialized:"`` for its pickles).
FORM_KEY = ":ccmbrl:"
#: The ``data`` entry naming the format.
FORMAT_KEY = "ccmbrl_format"
#: The format written: SB3's layout plus the world model's own checkpoint.
FORMAT = "ccmbrl.MPCAgent/3"
#: The previous format (world model as ``data`` entries and weights in ``policy.pth``): read.
FORMAT_2 = "ccmbrl.MPCAgent/2"
#: Format 1's member of JSON forms (read for old zips, no longer written).
LEGACY_MEMBER = "ccmbrl_agent.json"
LEGACY_FORMAT = "ccmbrl.MPCAgent/1"
#: The member holding the world model (its own checkpoint format, not a ``.pth`` SB3 reads).
WORLD_MODEL_MEMBER = "world_model.pt"
#: Prefix of the world model's entries in the policy's state dict.
WORLD_MODEL_PREFIX = "world_model."
REQUIRED_MEMBERS = ("data", "policy.pth")
_PICKLED = ":serialized:"
_NUMERIC_KINDS = "biuf"


# -- plugins that serialise themselves (their registry lives with the plugins, ccmbrl.losses) ---
def _plugin_json(plugin: Any) -> dict[str, Any] | None:
    """The ``{"type", "config"}`` form of a registered plugin with JSON values, else ``None``."""
    form = plugin_spec(plugin)
    return form if form is not None and _is_plain(form["config"]) else None


# -- JSON forms of what SB3 would pickle ----------------------------------------------------------
def _numpy_default(value: Any) -> Any:
    """``json.dumps``' fallback: numpy scalars (e.g. ``VecMonitor``'s float32 returns)."""
    if isinstance(value, np.generic) and value.dtype.kind in _NUMERIC_KINDS:
        return value.item()
    raise TypeError(f"{type(value).__name__} has no JSON form")


def _is_plain(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        return False
    return not (isinstance(value, dict) and (FORM_KEY in value or _PICKLED in value))


def _to_json(value: Any) -> dict[str, Any] | None:
    """A JSON form of an attribute SB3 would pickle, or ``None`` when there is none."""
    if isinstance(value, gym.Space):
        try:
            return {"kind": "space", "space": space_to_json(value)}
        except TypeError:
            return None
    if isinstance(value, np.ndarray) and value.dtype.kind in _NUMERIC_KINDS:
        return {
            "kind": "ndarray",
            "dtype": value.dtype.name,
            "shape": list(value.shape),
            "data": value.tolist(),
        }
    if isinstance(value, np.generic) and value.dtype.kind in _NUMERIC_KINDS:
        return {"kind": "scalar", "dtype": value.dtype.name, "data": value.item()}
    if isinstance(value, type) and issubclass(value, WorldModel):
        name = next((k for k, v in MODELS.items() if v is value), None)
        return None if name is None else {"kind": "world_model_class", "name": name}
    if isinstance(value, list) and all(_plugin_json(p) is not None for p in value):
        return {"kind": "plugins", "plugins": [_plugin_json(p) for p in value]}
    if isinstance(value, collections.deque):
        try:
            items = json.loads(json.dumps(list(value), default=_numpy_default))
        except (TypeError, ValueError):
            return None
        return {"kind": "deque", "maxlen": value.maxlen, "items": items}
    return None


def _from_json(form: Any) -> Any:
    """The value of a JSON form written by :func:`_to_json` (``ValueError`` for a bad one)."""
    if not isinstance(form, dict):
        raise ValueError(f"a JSON form must be an object, not {form!r}")
    kind = form.get("kind")
    if kind == "space":
        return space_from_json(form["space"])
    if kind in ("ndarray", "scalar"):
        dtype = np.dtype(str(form["dtype"]))
        if dtype.kind not in _NUMERIC_KINDS:
            raise ValueError(f"dtype {dtype} is not numeric")
        arr = np.asarray(form["data"], dtype=dtype)
        if kind == "scalar":
            return arr[()]
        if "shape" in form:  # an empty array's shape is not in its nested list
            arr = arr.reshape([int(n) for n in form["shape"]])
        return arr
    if kind == "world_model_class":
        if form["name"] not in MODELS:
            raise ValueError(
                f"unknown world model {form['name']!r} (known: {sorted(MODELS)}): import or "
                "register_model the class before loading"
            )
        return MODELS[form["name"]]
    if kind == "plugins":
        return [plugin_from_spec(spec) for spec in form["plugins"]]
    if kind == "deque":
        maxlen = form["maxlen"]
        if not (maxlen is None or (isinstance(maxlen, int) and maxlen >= 0)):
            raise ValueError(f"deque maxlen={maxlen!r} is not a whole number >= 0")
        return collections.deque(list(form["items"]), maxlen=maxlen)
    raise ValueError(f"unknown kind {kind!r}")


def _no_form_error(name: str, value: Any) -> ValueError:
    """The ``save`` error for an attribute with no JSON form, with the fix."""
    shown = repr(value)
    shown = shown if len(shown) <= 120 else f"{shown[:117]}..."
    if name == "plugins":
        fix = (
            "a plugin is saved by its config(): give its class config() -> dict of JSON values "
            "(and from_config, or a constructor taking them) and register it with "
            "ccmbrl.agents.register_plugin; or save with agent.save(path, exclude=['plugins']) "
            "and pass plugins=[...] to MPCAgent.load(path, plugins=[...])"
        )
    elif name == "world_model_class":
        fix = (
            "register the class with ccmbrl.models.register_model (and import it before "
            "MPCAgent.load), so the zip can name it"
        )
    elif name == "learning_rate":
        fix = (
            "a schedule is code, which a zip holds only as a pickle: save with "
            "agent.save(path, exclude=['learning_rate']) and pass learning_rate=<the schedule> "
            "to MPCAgent.load, or use a constant learning rate"
        )
    else:
        fix = (
            f"save with agent.save(path, exclude=[{name!r}]) and pass {name}=... to "
            "MPCAgent.load, or give it a plain value (number, string, list, dict, array)"
        )
    return ValueError(
        f"cannot save attribute {name}={shown}: it has no JSON form, and MPCAgent.save writes no "
        f"pickles (a pickle in a zip can run code when loaded); {fix}"
    )


# -- paths and zip checks ----------------------------------------------------------------------
def zip_path(path: str | os.PathLike, reading: bool) -> Path:
    """The file SB3 reads or writes for ``path``: ``.zip`` added when there is no suffix.

    :param path: the path given to ``save`` or ``load``
    :param reading: for ``load`` (an existing file without the suffix is taken as is)
    :return: the zip's path
    """
    path = Path(path)
    if reading:
        if not path.exists() and path.suffix == "":
            return Path(f"{path}.zip")
        return path
    return path if path.suffix else Path(f"{path}.zip")


def check_agent_zip(path: Any) -> set[str] | None:
    """Raise a clear ``ValueError`` for a missing, foreign, damaged or incomplete agent zip.

    :param path: a path, or a file-like object (checked and rewound)
    :return: the zip's member names (``None`` only for unseekable file objects)
    """
    if hasattr(path, "read"):
        if not (hasattr(path, "seek") and hasattr(path, "tell")):
            return None
        start, label, source = path.tell(), repr(path), path
    else:
        source = zip_path(path, reading=True)
        label = repr(str(source))
        if not source.is_file():
            raise FileNotFoundError(
                f"no saved agent at {label}: pass the path given to agent.save (a .zip file)"
            )
    try:
        with zipfile.ZipFile(source) as z:
            names = set(z.namelist())
            bad = z.testzip()  # reads every member and checks its CRC-32
    except (
        zipfile.BadZipFile,
        zlib.error,
        EOFError,
        OSError,
        ValueError,
        NotImplementedError,
    ) as e:
        raise ValueError(
            f"{label} is not a readable zip file ({type(e).__name__}: {e}): it is damaged or "
            "not an agent; pass a file written by MPCAgent.save"
        ) from None
    finally:
        if hasattr(path, "read"):
            path.seek(start)
    if bad is not None:
        raise ValueError(
            f"{label} is damaged: its member {bad!r} fails the zip CRC check; use an intact copy "
            "(agent.save writes atomically, so the last completed save is whole)"
        )
    missing = [m for m in REQUIRED_MEMBERS if m not in names]
    if missing:
        hint = (
            " (it looks like a WorldModel.save file: load it with WorldModel.load)"
            if any(n.endswith("data.pkl") for n in names)
            else ""
        )
        raise ValueError(
            f"{label} lacks the zip member(s) {missing}: it is not a complete agent zip{hint}; "
            "pass a file written by MPCAgent.save"
        )
    return names


# -- the archive ---------------------------------------------------------------------------------
@dataclasses.dataclass
class AgentArchive:
    """What an agent zip holds, as values: written by :meth:`write`, read by :meth:`read`.

    ``MPCAgent.save`` builds one from the agent's attributes and policy and writes it;
    ``MPCAgent.load`` reads one and builds the agent through its constructor. The archive knows
    the zip's layout and the JSON forms, not the agent.

    :param attributes: the agent's saved attributes by name (plain values, spaces, arrays,
        plugins, deques, the ``MPCPolicy`` class; each written as JSON)
    :param policy_state: the policy's whole state dict (SB3's ``get_parameters()["policy"]``),
        the world model's entries (prefix ``world_model.``) included
    :param world_model: the policy's world model, written as ``world_model.pt``; ``None`` only
        for a zip of format 2 or older, whose world model is the ``attributes``
        ``world_model_class`` and ``world_model_config`` plus the entries in ``policy_state``
    :param variables: SB3's ``pytorch_variables`` (tensors by dotted attribute name)
    :param label: the zip, for messages
    :param format: the zip's format (:data:`FORMAT` for a new archive; ``None`` for a zip whose
        ``data`` names none: SB3's own, or format 1)
    """

    attributes: dict[str, Any]
    policy_state: dict[str, torch.Tensor]
    world_model: WorldModel | None = None
    variables: dict[str, Any] = dataclasses.field(default_factory=dict)
    label: str = "the agent zip"
    format: str | None = FORMAT

    # -- writing -------------------------------------------------------------------------------
    def data(self) -> dict[str, Any]:
        """The ``data`` member: every attribute in a JSON form.

        :return: a JSON-serialisable dict (no ``":serialized:"`` entries)
        """
        data: dict[str, Any] = {FORMAT_KEY: FORMAT}
        for key, value in self.attributes.items():
            if key == "policy_class":
                if value is not MPCPolicy:
                    raise _no_form_error(key, value)
                data[key] = "MPCPolicy"  # what MPCAgent(policy=...) and SB3's load accept
            elif _is_plain(value):
                data[key] = value
            else:
                form = _to_json(value)
                if form is None:
                    raise _no_form_error(key, value)
                data[key] = {":type:": str(type(value)), FORM_KEY: form}
        return data

    def write(self, path: Any) -> None:
        """Write the zip, atomically for a path (a crash mid-save leaves the previous file).

        Everything is encoded before anything is written, so an attribute with no JSON form
        leaves no file behind.

        :param path: destination (``.zip`` added when it has no suffix) or a writable file object
        """
        if self.world_model is None:
            raise ValueError(
                "AgentArchive.write needs the world model (world_model=policy.world_model): "
                f"format {FORMAT} stores it as {WORLD_MODEL_MEMBER}"
            )
        model_class = type(self.world_model)
        if _to_json(model_class) is None:  # refused here, before anything is written
            raise _no_form_error("world_model_class", model_class)
        data = self.data()
        if hasattr(path, "write"):
            buf = io.BytesIO()
            self._write_zip(buf, data)
            path.write(buf.getvalue())
            return
        target = zip_path(path, reading=False)
        if target.is_dir():
            raise ValueError(f"{str(target)!r} is a folder: pass a file name for the agent zip")
        with atomic_path(target, suffix=".zip") as tmp:
            self._write_zip(tmp, data)

    def _write_zip(self, target: Any, data: dict[str, Any]) -> None:
        """SB3's zip layout (``save_util.save_to_zip_file``) plus ``world_model.pt``.

        Stored uncompressed, as SB3 does: deflating the weights took most of a save and won
        little (float weights barely compress); every member still carries the zip's CRC-32."""
        assert self.world_model is not None
        rest = {k: v for k, v in self.policy_state.items() if not k.startswith(WORLD_MODEL_PREFIX)}
        with zipfile.ZipFile(target, mode="w", compression=zipfile.ZIP_STORED) as archive:
            archive.writestr("data", json.dumps(data, indent=4))
            with archive.open("pytorch_variables.pth", mode="w", force_zip64=True) as f:
                torch.save(dict(self.variables), f)
            with archive.open("policy.pth", mode="w", force_zip64=True) as f:
                torch.save(rest, f)
            with archive.open(WORLD_MODEL_MEMBER, mode="w", force_zip64=True) as f:
                self.world_model.save(f)
            archive.writestr("_stable_baselines3_version", sb3.__version__)
            archive.writestr("system_info.txt", get_system_info(print_info=False)[1])

    # -- reading -------------------------------------------------------------------------------
    @classmethod
    def read(
        cls,
        path: Any,
        *,
        allow_pickle: bool = False,
        skip: Collection[str] = (),
        droppable: Collection[str] = (),
        print_system_info: bool = False,
    ) -> AgentArchive:
        """Check and read a zip; nothing is unpickled unless ``allow_pickle``.

        :param path: the zip (a path or a seekable file object, rewound afterwards)
        :param allow_pickle: unpickle SB3's ``":serialized:"`` entries (runs code from the file:
            only for trusted files)
        :param skip: attribute names not to decode (the caller replaces them), so a pickled
            entry named here is never unpickled
        :param droppable: attributes whose pickled entries may be dropped unread (rebuilt, or
            reset before learning), when there is no JSON form of them
        :param print_system_info: print the saving and the current system's info
        :return: the archive
        """
        names = check_agent_zip(path)
        label = repr(path) if hasattr(path, "read") else repr(str(zip_path(path, reading=True)))
        where = repr(path) if hasattr(path, "read") else str(zip_path(path, reading=True))
        raw, legacy, params, world_model = _read_members(path, label, where, print_system_info)
        fmt = raw.get(FORMAT_KEY)
        if _version(fmt) > _version(FORMAT):
            raise ValueError(
                f"{label} is of format {fmt!r}, newer than this ccmbrl reads ({FORMAT}): "
                "upgrade ccmbrl to load it"
            )
        if fmt == FORMAT and names is not None and WORLD_MODEL_MEMBER not in names:
            raise ValueError(
                f"{label} lacks the zip member(s) [{WORLD_MODEL_MEMBER!r}]: it is not a "
                "complete agent zip; pass a file written by MPCAgent.save"
            )
        attributes = _decode(raw, legacy, label, allow_pickle, set(skip), set(droppable))
        policy_state = params.pop("policy", None)
        if not isinstance(policy_state, dict):
            raise ValueError(f"{label}: policy.pth is not a state dict: use MPCAgent.save")
        if world_model is not None:
            stray = sorted(k for k in policy_state if k.startswith(WORLD_MODEL_PREFIX))
            if stray:
                raise ValueError(
                    f"{label}: policy.pth holds world-model entries ({stray[0]!r}, ...), which "
                    f"belong in {WORLD_MODEL_MEMBER}: the file is damaged or was edited"
                )
            model_state = {
                f"{WORLD_MODEL_PREFIX}{k}": v for k, v in world_model.state_dict().items()
            }
            policy_state = {**model_state, **policy_state}
        return cls(
            attributes=attributes,
            policy_state=policy_state,
            world_model=world_model,
            variables=params.pop("pytorch_variables", None) or {},
            label=label,
            format=fmt if isinstance(fmt, str) else None,
        )

    def parameters(self) -> dict[str, dict[str, torch.Tensor]]:
        """The weights as SB3's ``set_parameters`` takes them.

        :return: ``{"policy": the policy's whole state dict}``
        """
        return {"policy": dict(self.policy_state)}


def _version(fmt: Any) -> int:
    """The number of a ``"ccmbrl.MPCAgent/<n>"`` format (0 for none or another name)."""
    head, _, number = str(fmt).rpartition("/")
    return int(number) if head == "ccmbrl.MPCAgent" and number.isdigit() else 0


def _read_members(
    path: Any, label: str, where: str, print_system_info: bool
) -> tuple[dict[str, Any], Any, dict[str, Any], WorldModel | None]:
    """``(data JSON, format 1's JSON member or None, {.pth stem: tensors}, world model)``."""
    source = path if hasattr(path, "read") else zip_path(path, reading=True)
    world_model = None
    with zipfile.ZipFile(source) as z:
        names = set(z.namelist())
        try:
            raw = json.loads(z.read("data"))
            legacy = json.loads(z.read(LEGACY_MEMBER)) if LEGACY_MEMBER in names else None
        except (ValueError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{label} has a damaged JSON member ({e}): use an intact copy"
            ) from None
        if print_system_info:
            print("== SAVED MODEL SYSTEM INFO ==")
            if "system_info.txt" in names:
                print(z.read("system_info.txt").decode("utf-8", "replace"))
            print("== CURRENT SYSTEM INFO ==")
            get_system_info()
        params = {}
        for member in sorted(n for n in names if n.endswith(".pth")):
            try:
                with z.open(member) as f:
                    obj = torch.load(io.BytesIO(f.read()), map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001  (pickle refusals, damaged tensors)
                raise ValueError(
                    f"{label}: member {member!r} is not a plain tensor file "
                    f"({type(e).__name__}); ccmbrl never unpickles it: use an intact file "
                    "written by MPCAgent.save"
                ) from None
            params[member[: -len(".pth")]] = obj
        if WORLD_MODEL_MEMBER in names:
            stream = io.BytesIO(z.read(WORLD_MODEL_MEMBER))
            stream.name = f"{where}/{WORLD_MODEL_MEMBER}"  # what WorldModel.load's messages say
            world_model = WorldModel.load(stream)
    if hasattr(path, "seek"):
        path.seek(0)
    if not isinstance(raw, dict):
        raise ValueError(f"{label}: its data member is not a JSON object: use MPCAgent.save")
    return raw, legacy, params, world_model


def _decoded(form: Any, where: str) -> Any:
    """:func:`_from_json`, with a damaged form reported as ``where`` (the zip and the entry)."""
    try:
        return _from_json(form)
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{where} is damaged ({e}): use an intact copy") from None


def _decode(
    raw: dict[str, Any],
    legacy: Any,
    label: str,
    allow_pickle: bool,
    skip: set[str],
    droppable: set[str],
) -> dict[str, Any]:
    """The attributes in a zip's ``data`` member, decoded without unpickling by default.

    :param raw: the ``data`` member's JSON
    :param legacy: format 1's ``ccmbrl_agent.json`` member, or ``None``
    :param label: the zip, for messages
    :param allow_pickle: unpickle SB3's ``":serialized:"`` entries (runs code from the file)
    :param skip: names never decoded (the caller replaces them)
    :param droppable: names whose pickled entries may be dropped unread
    :return: ``{attribute: value}``
    """
    data: dict[str, Any] = {}
    pickled = []
    for key, value in raw.items():
        if key in skip or key == FORMAT_KEY:
            continue
        if isinstance(value, dict) and FORM_KEY in value:
            data[key] = _decoded(value[FORM_KEY], f"{label}: the data entry {key!r}")
        elif isinstance(value, dict) and _PICKLED in value:
            pickled.append(key)
        else:
            data[key] = value
    if not pickled:
        return data
    if allow_pickle:
        data.update(json_to_data(json.dumps({k: raw[k] for k in pickled})))
        return data
    forms: dict[str, Any] = {}
    if isinstance(legacy, dict) and legacy.get("format") == LEGACY_FORMAT:
        forms = legacy.get("attributes") or {}
    needed = []
    for key in pickled:
        if key in forms:
            data[key] = _decoded(forms[key], f"{label}: {LEGACY_MEMBER} entry {key!r}")
        elif key not in droppable:
            needed.append(key)
    if needed:
        raise ValueError(
            f"{label} holds pickled entries {sorted(needed)} (a zip of SB3's own save or of an "
            "older ccmbrl), and unpickling a file can run code from it, so MPCAgent.load never "
            "does by default. If you trust the file, load it with MPCAgent.load(path, "
            "allow_pickle=True) and re-save it with agent.save(path) (which writes no pickles); "
            "or pass the values by name: MPCAgent.load(path, "
            f"custom_objects={{{needed[0]!r}: ...}})"
        )
    return data
