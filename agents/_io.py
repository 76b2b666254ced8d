"""Saving and loading MPCAgent zips and replay buffers: data formats only, never a pickle.

:func:`save_agent` writes SB3's zip layout (members ``data``, ``policy.pth``,
``pytorch_variables.pth``, ``_stable_baselines3_version``, ``system_info.txt``), but where SB3
would cloudpickle an attribute into ``data`` (spaces, arrays, the world-model class, plugins,
deques) it writes a JSON form ``{":ccmbrl:": form}``; an attribute with no JSON form is refused
with the fix. The world model's weights are in ``policy.pth`` (a weights-only tensor file) and its
constructor arguments are the JSON entry ``world_model_config``.

:func:`load_agent` never unpickles unless asked to (``allow_pickle=True``): it decodes the JSON,
reads every ``.pth`` member with ``torch.load(weights_only=True)`` and builds the agent through
its constructor, so a loaded agent passes the checks a new one does. Zips of the previous format
(pickles in ``data`` plus a ``ccmbrl_agent.json`` member of JSON forms) load without unpickling
too; zips of SB3's own ``save`` need ``allow_pickle=True``.

:func:`save_buffer` / :func:`load_buffer` are SB3's ``save_replay_buffer`` /
``load_replay_buffer``: the buffer is written as a :class:`~ccmbrl.data.TransitionDataset` folder
(atomic, checksummed, raw arrays plus a JSON header).
"""

from __future__ import annotations

import collections
import io
import json
import numbers
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.save_util import json_to_data, recursive_setattr
from stable_baselines3.common.utils import check_for_correct_spaces, get_system_info

from ccmbrl._atomic import atomic_path
from ccmbrl.agents._setup import check_spaces, env_base_id
from ccmbrl.agents.buffer import attach_replay_buffer
from ccmbrl.data import TransitionDataset, space_from_json, space_to_json
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models.base import MODELS, WorldModel
from ccmbrl.training import check_dataset_env

#: Key of a JSON form inside a ``data`` entry (SB3 uses ``":serialized:"`` for its pickles).
FORM_KEY = ":ccmbrl:"
#: The ``data`` entry naming this format.
FORMAT_KEY = "ccmbrl_format"
FORMAT = "ccmbrl.MPCAgent/2"
#: The previous format's member of JSON forms (read for old zips, no longer written).
LEGACY_MEMBER = "ccmbrl_agent.json"
LEGACY_FORMAT = "ccmbrl.MPCAgent/1"
REQUIRED_MEMBERS = ("data", "policy.pth")
_PICKLED = ":serialized:"
#: Attributes not saved: rebuilt from the others (``lr_schedule`` from ``learning_rate``).
_DERIVED = {"lr_schedule"}
#: Pickled entries of old zips a load without unpickling drops: rebuilt, or reset before learning.
_DROPPABLE = {
    "policy_class",
    "lr_schedule",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "ep_info_buffer",
    "ep_success_buffer",
}
_NUMERIC_KINDS = "biuf"

#: ``MPCAgent.__init__`` arguments restored from the zip, and the attribute holding each.
CONSTRUCTOR_ATTRIBUTES = {
    "beta": "beta",
    "planner": "planner",
    "horizon": "horizon",
    "planner_kwargs": "planner_kwargs",
    "objective": "objective",
    "cost_Q": "cost_Q",
    "cost_R": "cost_R",
    "goal_state": "goal_state",
    "learning_rate": "learning_rate",
    "learning_starts": "learning_starts",
    "exploration_beta": "exploration_beta",
    "train_freq": "train_freq",
    "n_epochs": "n_epochs",
    "batch_size": "batch_size",
    "buffer_size": "buffer_size",
    "policy_kwargs": "policy_kwargs",
    "stats_window_size": "_stats_window_size",
    "tensorboard_log": "tensorboard_log",
    "verbose": "verbose",
    "seed": "seed",
}
#: Non-negative integer counters restored after construction.
_COUNTERS = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start", "_episode_num")
#: Other attributes restored after construction (checked where they are restored).
_STATE = {
    *_COUNTERS,
    "_n_updates",
    "_last_fit_timestep",
    "_current_progress_remaining",
    "start_time",
    "ep_info_buffer",
    "ep_success_buffer",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "world_model_config",
    "goal_obs",
    "base_env_id",
    "n_envs",
}
#: Every name ``load`` accepts as an override (``custom_objects`` or keyword arguments).
_OVERRIDABLE = {
    *CONSTRUCTOR_ATTRIBUTES,
    *CONSTRUCTOR_ATTRIBUTES.values(),
    *_STATE,
    "plugins",
    "world_model_class",
    "policy_class",
    "observation_space",
    "action_space",
}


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


# -- JSON forms of what SB3 would pickle ----------------------------------------------------------
def _plugin_json(plugin: Any) -> dict[str, Any] | None:
    if type(plugin) is not ControllabilityLoss:
        return None
    return {"type": "ControllabilityLoss", **plugin.config()}


def _numpy_default(value: Any) -> Any:
    """``json.dumps``' fallback: numpy scalars (e.g. ``VecMonitor``'s float32 returns)."""
    if isinstance(value, np.generic) and value.dtype.kind in _NUMERIC_KINDS:
        return value.item()
    raise TypeError(f"{type(value).__name__} has no JSON form")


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
        plugins = []
        for spec in form["plugins"]:
            spec = dict(spec)
            if spec.pop("type", None) != "ControllabilityLoss":
                raise ValueError(f"unknown plugin {spec!r}")
            plugins.append(ControllabilityLoss(**spec))
        return plugins
    if kind == "deque":
        maxlen = form["maxlen"]
        if not (maxlen is None or (isinstance(maxlen, int) and maxlen >= 0)):
            raise ValueError(f"deque maxlen={maxlen!r} is not a whole number >= 0")
        return collections.deque(list(form["items"]), maxlen=maxlen)
    raise ValueError(f"unknown kind {kind!r}")


def _is_plain(value: Any) -> bool:
    try:
        json.dumps(value, allow_nan=True)
    except (TypeError, ValueError):
        return False
    return not (isinstance(value, dict) and (FORM_KEY in value or _PICKLED in value))


def _no_form_error(name: str, value: Any) -> ValueError:
    """The ``save`` error for an attribute with no JSON form, with the fix."""
    shown = repr(value)
    shown = shown if len(shown) <= 120 else f"{shown[:117]}..."
    if name == "plugins":
        fix = (
            "only ControllabilityLoss has a JSON form; save with agent.save(path, "
            "exclude=['plugins']) and pass plugins=[...] to MPCAgent.load(path, plugins=[...])"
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


def agent_data(agent: Any, exclude: Any = None, include: Any = None) -> dict[str, Any]:
    """The zip's ``data`` member: every attribute SB3 would save, each in a JSON form.

    :param agent: the agent being saved
    :param exclude: attribute names to leave out, in addition to the default ones
    :param include: attribute names to save even though they are excluded by default
    :return: a JSON-serialisable dict (no ``":serialized:"`` entries)
    """
    excluded = set(exclude or []) | set(agent._excluded_save_params()) | _DERIVED
    excluded -= set(include or [])
    state_dicts, torch_vars = agent._get_torch_save_params()
    excluded |= {name.split(".")[0] for name in [*state_dicts, *(torch_vars or [])]}
    data: dict[str, Any] = {FORMAT_KEY: FORMAT}
    for key, value in agent.__dict__.items():
        if key in excluded:
            continue
        if key == "policy_class":
            if value.__name__ != "MPCPolicy" or value.__module__ != "ccmbrl.agents.policy":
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


def _write_zip(target: Any, data: dict[str, Any], agent: Any) -> None:
    """SB3's zip layout (``save_util.save_to_zip_file``), with ``data`` already JSON.

    Stored uncompressed, as SB3 does: deflating the weights took 90% of a save and won little
    (float weights barely compress); every member still carries the zip's CRC-32."""
    _, torch_vars = agent._get_torch_save_params()
    with zipfile.ZipFile(target, mode="w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr("data", json.dumps(data, indent=4))
        with archive.open("pytorch_variables.pth", mode="w", force_zip64=True) as f:
            torch.save({name: _attr(agent, name) for name in torch_vars or []}, f)
        for name, state_dict in agent.get_parameters().items():
            with archive.open(f"{name}.pth", mode="w", force_zip64=True) as f:
                torch.save(state_dict, f)
        archive.writestr("_stable_baselines3_version", sb3.__version__)
        archive.writestr("system_info.txt", get_system_info(print_info=False)[1])


def _attr(agent: Any, dotted: str) -> Any:
    value = agent
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def save_agent(agent: Any, path: Any, exclude: Any = None, include: Any = None) -> None:
    """``MPCAgent.save``: SB3's zip layout with only JSON and weights-only tensors, atomically.

    :param agent: the agent
    :param path: destination path (``.zip`` added without a suffix) or a writable file object
    :param exclude: attribute names to leave out, in addition to the default ones
    :param include: attribute names to save even though they are excluded by default
    """
    data = agent_data(agent, exclude, include)  # refuses what has no JSON form, before writing
    if hasattr(path, "write"):
        buf = io.BytesIO()
        _write_zip(buf, data, agent)
        path.write(buf.getvalue())
        return
    target = zip_path(path, reading=False)
    if target.is_dir():
        raise ValueError(f"{str(target)!r} is a folder: pass a file name for the agent zip")
    with atomic_path(target, suffix=".zip") as tmp:
        _write_zip(tmp, data, agent)


# -- env checks -------------------------------------------------------------------------------
def check_env_id(expected: str | None, env: Any, what: str) -> None:
    """Refuse an env of another base env than the agent was built for.

    :param expected: the agent's ``base_env_id``
    :param env: the new env
    :param what: the action, for the message (e.g. ``"load 'mpc.zip' onto"``)
    """
    got = env_base_id(env)
    if expected is not None and got is not None and got != expected:
        raise ValueError(
            f"cannot {what} this env: the agent was trained on {expected!r} but the env is "
            f"{got!r} (same spaces or not, its dynamics differ); pass an env of {expected!r}, "
            "or build a new agent for this env"
        )


def set_env_checked(agent: Any, sb3_set_env: Any, env: Any, force_reset: bool) -> None:
    """``MPCAgent.set_env`` (``sb3_set_env``: SB3's, bound to the agent): refuse another base
    env, and name the spaces the agent was built for when SB3 refuses the env's.

    :param agent: the agent
    :param sb3_set_env: SB3's ``set_env`` bound to the agent
    :param env: the new env
    :param force_reset: reset it before the next ``learn``
    """
    spaces_of = (getattr(env, "observation_space", None), getattr(env, "action_space", None))
    if spaces_of == (agent.observation_space, agent.action_space):  # else SB3's message below
        check_env_id(agent.base_env_id, env, "set_env to")
    try:
        sb3_set_env(env, force_reset=force_reset)
    except (ValueError, AssertionError) as err:
        raise ValueError(
            f"{err}. This MPCAgent was built for observation space {agent.observation_space} "
            f"and action space {agent.action_space}: pass an env with exactly these spaces"
        ) from err


# -- reading a zip -------------------------------------------------------------------------------
def _read_zip(path: Any, label: str, print_system_info: bool) -> tuple[Any, Any, dict[str, Any]]:
    """``(data JSON, legacy member JSON or None, {member stem: weights-only tensors})``."""
    source = path if hasattr(path, "read") else zip_path(path, reading=True)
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
    if hasattr(path, "seek"):
        path.seek(0)
    if not isinstance(raw, dict):
        raise ValueError(f"{label}: its data member is not a JSON object: use MPCAgent.save")
    return raw, legacy, params


def decode_data(
    raw: dict[str, Any],
    legacy: Any,
    label: str,
    allow_pickle: bool,
    overrides: dict[str, Any],
) -> dict[str, Any]:
    """The attributes in a zip's ``data`` member, decoded without unpickling by default.

    :param raw: the ``data`` member's JSON
    :param legacy: the previous format's ``ccmbrl_agent.json`` member, or ``None``
    :param label: the zip, for messages
    :param allow_pickle: unpickle SB3's ``":serialized:"`` entries (runs code from the file)
    :param overrides: values replacing saved ones by name; their entries are never decoded
    :return: ``{attribute: value}``
    """
    data: dict[str, Any] = {}
    pickled = []
    for key, value in raw.items():
        if key in overrides or key == FORMAT_KEY:
            continue
        if isinstance(value, dict) and FORM_KEY in value:
            try:
                data[key] = _from_json(value[FORM_KEY])
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(
                    f"{label}: the data entry {key!r} is damaged ({e}): use an intact copy"
                ) from None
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
            try:
                data[key] = _from_json(forms[key])
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(
                    f"{label}: {LEGACY_MEMBER} entry {key!r} is damaged ({e}): use an intact copy"
                ) from None
        elif key not in _DROPPABLE:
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


def _whole(value: Any, name: str, label: str, low: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise ValueError(
            f"{label}: {name}={value!r} must be a whole number >= {low}: the file is damaged or "
            "was edited; use an intact file written by MPCAgent.save"
        )
    return int(value)


def _restore_state(agent: Any, data: dict[str, Any], label: str, keep_last_obs: bool) -> None:
    """Set the saved counters, episode statistics and world-model facts on a new agent."""
    for name in _COUNTERS:
        if name in data:
            setattr(agent, name, _whole(data[name], name, label))
    if "_n_updates" in data:
        agent._n_updates = _whole(data["_n_updates"], "_n_updates", label)
    last_fit = data.get("_last_fit_timestep")
    if last_fit is not None:
        last_fit = _whole(last_fit, "_last_fit_timestep", label)
    agent._last_fit_timestep = last_fit
    progress = data.get("_current_progress_remaining", 1.0)
    if not (isinstance(progress, numbers.Real) and 0.0 <= float(progress) <= 1.0):
        raise ValueError(f"{label}: _current_progress_remaining={progress!r} is not in [0, 1]")
    agent._current_progress_remaining = float(progress)
    if isinstance(data.get("start_time"), numbers.Real):
        agent.start_time = data["start_time"]
    window = agent._stats_window_size
    for name in ("ep_info_buffer", "ep_success_buffer"):
        saved = data.get(name)  # recreated when absent (zips of the previous format)
        if not isinstance(saved, collections.deque):
            saved = collections.deque(maxlen=window)
        setattr(agent, name, collections.deque(saved, maxlen=window))
    config = data.get("world_model_config")
    if config is not None and not isinstance(config, dict):
        raise ValueError(f"{label}: world_model_config={config!r} is not a JSON object")
    agent.world_model_config = config
    goal_obs = data.get("goal_obs")
    if goal_obs is not None and not isinstance(goal_obs, np.ndarray):
        raise ValueError(f"{label}: goal_obs is not an array of the observation space's shape")
    agent.goal_obs = goal_obs
    if keep_last_obs:
        for name in ("_last_obs", "_last_episode_starts", "_last_original_obs"):
            value = data.get(name)
            setattr(agent, name, value if isinstance(value, np.ndarray) else None)


def build_agent(
    cls: Any,
    data: dict[str, Any],
    params: dict[str, Any],
    label: str,
    env: Any,
    device: torch.device | str,
    force_reset: bool,
) -> Any:
    """The agent a zip describes, built through ``cls``' constructor (its argument checks).

    :param cls: the agent class
    :param data: the decoded attributes (:func:`decode_data`, overrides applied)
    :param params: the ``.pth`` members' tensors (``policy``, ``pytorch_variables``)
    :param label: the zip, for messages
    :param env: env to run on, or ``None``
    :param device: torch device
    :param force_reset: reset the env before the next ``learn``
    :return: the agent, weights and counters restored
    """
    from ccmbrl.agents.policy import MPCPolicy

    if "observation_space" not in data or "action_space" not in data:
        raise ValueError(f"{label} lacks the observation and action spaces: use MPCAgent.save")
    obs_space, act_space = data["observation_space"], data["action_space"]
    if not (isinstance(obs_space, gym.Space) and isinstance(act_space, gym.Space)):
        raise ValueError(f"{label}: its observation or action space is not a space")
    check_spaces(obs_space, act_space)
    base_id = data.get("base_env_id")
    if base_id is not None and not isinstance(base_id, str):
        raise ValueError(
            f"{label}: base_env_id={base_id!r} is not a Gymnasium id (a str such as "
            "'Pendulum-v1'): the file is damaged or was edited"
        )
    if env is not None:
        verbose = data.get("verbose", 0)
        env = cls._wrap_env(env, verbose if isinstance(verbose, int) else 0)
        check_for_correct_spaces(env, obs_space, act_space)
        check_env_id(base_id, env, f"load {label} onto")
    kwargs = {arg: data[attr] for arg, attr in CONSTRUCTOR_ATTRIBUTES.items() if attr in data}
    if isinstance(kwargs.get("policy_kwargs"), dict):
        kwargs["policy_kwargs"] = dict(kwargs["policy_kwargs"])
        kwargs["policy_kwargs"].pop("device", None)  # as SB3's load: the device is the caller's
    model_class = data.get("world_model_class")
    if model_class is not None and not (
        isinstance(model_class, type) and issubclass(model_class, WorldModel)
    ):
        raise ValueError(f"{label}: world_model_class={model_class!r} is not a WorldModel class")
    agent = cls(
        model_class if model_class is not None else "auto",
        env,
        device=device,
        _init_setup_model=False,
        **kwargs,
    )
    policy_class = data.get("policy_class", "MPCPolicy")
    if isinstance(policy_class, type) and issubclass(policy_class, MPCPolicy):
        agent.policy_class = policy_class  # a custom policy class, unpickled on request
    elif policy_class != "MPCPolicy":
        raise ValueError(f"{label}: policy_class={policy_class!r} is not MPCPolicy")
    if "plugins" in data:
        if not isinstance(data["plugins"], (list, tuple)):
            raise ValueError(f"{label}: plugins={data['plugins']!r} is not a list of plugins")
        agent.plugins = list(data["plugins"])
    if env is None:
        agent.observation_space, agent.action_space = obs_space, act_space
        if "n_envs" in data:
            agent.n_envs = _whole(data["n_envs"], "n_envs", label, low=1)
    agent.base_env_id = base_id
    _restore_state(agent, data, label, keep_last_obs=env is None or not force_reset)
    agent._setup_model()
    for name, value in (params.pop("pytorch_variables", None) or {}).items():
        if value is not None:  # SB3's extra tensors (none for MPCAgent so far)
            recursive_setattr(agent, f"{name}.data", value.data)
    policy_state = params.pop("policy", None)
    if policy_state is None:
        raise ValueError(f"{label} lacks policy.pth: use a file written by MPCAgent.save")
    try:
        agent.set_parameters({"policy": policy_state}, exact_match=True, device=device)
    except (RuntimeError, ValueError, KeyError) as e:
        first = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise ValueError(
            f"{label}: the saved weights do not fit the agent it describes ({first}): the file "
            "is damaged or from another version"
        ) from None
    return agent


# -- MPCAgent.load ------------------------------------------------------------------------------
def load_agent(
    cls: Any,
    path: Any,
    *,
    env: Any = None,
    device: torch.device | str = "auto",
    custom_objects: dict[str, Any] | None = None,
    print_system_info: bool = False,
    force_reset: bool = True,
    allow_pickle: bool = False,
    **kwargs: Any,
) -> Any:
    """``MPCAgent.load``: check the zip, decode it (no unpickling unless ``allow_pickle``), build
    the agent through its constructor and restore its weights and counters.

    :param cls: the agent class
    :param path: the zip (path or seekable file object)
    :param env: env to run on (its spaces and base env must be the agent's)
    :param device: torch device
    :param custom_objects: values replacing saved attributes by name (never decoded)
    :param print_system_info: print the saving and the current system's info
    :param force_reset: reset the env before the next ``learn``
    :param allow_pickle: unpickle SB3's pickled ``data`` entries (only for trusted files)
    :param kwargs: more values replacing saved attributes by name (SB3's ``**kwargs``)
    :return: the agent
    """
    check_agent_zip(path)
    label = repr(path) if hasattr(path, "read") else repr(str(zip_path(path, reading=True)))
    overrides = {**(custom_objects or {}), **kwargs}
    unknown = sorted(set(overrides) - _OVERRIDABLE)
    if unknown:
        raise ValueError(
            f"MPCAgent.load got {unknown}, which are not MPCAgent arguments or saved "
            f"attributes: pass only names such as {sorted(CONSTRUCTOR_ATTRIBUTES)[:6]} ..."
        )
    raw, legacy, params = _read_zip(path, label, print_system_info)
    if "policy_kwargs" in kwargs and kwargs["policy_kwargs"] != raw.get("policy_kwargs"):
        raise ValueError(  # as SB3's load: the world model is rebuilt from the saved config
            f"policy_kwargs={kwargs['policy_kwargs']!r} differs from the saved "
            f"{raw.get('policy_kwargs')!r}: the world model is rebuilt from the zip, so drop it"
        )
    data = decode_data(raw, legacy, label, allow_pickle, overrides)
    data.update({CONSTRUCTOR_ATTRIBUTES.get(k, k): v for k, v in overrides.items()})
    try:
        return build_agent(cls, data, params, label, env, device, force_reset)
    except ValueError as err:
        if "spaces do not match" not in str(err):
            raise
        raise ValueError(
            f"cannot load {label} onto this env: {err}. Pass an env with the spaces the agent "
            "was trained on (same pixel env id, size and frames), or env=None to predict only"
        ) from err


# -- replay buffers -------------------------------------------------------------------------------
def _buffer_path(path: Any, what: str) -> Path:
    if hasattr(path, "read") or hasattr(path, "write"):
        raise TypeError(
            f"MPCAgent.{what} takes a folder path, not the file object {path!r}: the replay "
            "buffer is a TransitionDataset folder (raw arrays and a JSON header, no pickle)"
        )
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"MPCAgent.{what}(path={path!r}): pass a folder path (a str or Path)")
    return Path(path)


def save_buffer(agent: Any, path: Any) -> Path:
    """``MPCAgent.save_replay_buffer``: the buffer as a ``TransitionDataset`` folder at ``path``.

    :param agent: the agent
    :param path: the folder (SB3's ``CheckpointCallback`` names it ``..._steps.pkl``; it is
        still a dataset folder, not a pickle)
    :return: the folder written
    """
    target = _buffer_path(path, "save_replay_buffer")
    if agent.replay_buffer is None:
        raise ValueError("the agent has no replay buffer yet: build it with an env first")
    return agent.buffer_dataset().save(target)


def load_buffer(agent: Any, path: Any) -> None:
    """``MPCAgent.load_replay_buffer``: a fresh replay buffer holding the saved transitions.

    :param agent: the agent (its ``replay_buffer`` is replaced)
    :param path: a folder written by ``save_replay_buffer`` (or any ``TransitionDataset`` of
        the agent's env and spaces)
    """
    source = _buffer_path(path, "load_replay_buffer")
    dataset = TransitionDataset.load(source)
    if agent.base_env_id is not None:
        check_dataset_env(dataset, agent.base_env_id)
    if (
        dataset.observation_space != agent.observation_space
        or dataset.action_space != agent.action_space
    ):
        raise ValueError(
            f"the replay buffer at {str(source)!r} has observation space "
            f"{dataset.observation_space} and action space {dataset.action_space}, but the agent "
            f"has {agent.observation_space} and {agent.action_space}: load the buffer saved with "
            "this agent"
        )
    if len(dataset) > agent.buffer_size:
        raise ValueError(
            f"the replay buffer at {str(source)!r} holds {len(dataset)} transitions, more than "
            f"buffer_size={agent.buffer_size}: load the agent with "
            f"MPCAgent.load(path, buffer_size={len(dataset)})"
        )
    old_cleanup = getattr(agent, "_buffer_cleanup", None)
    agent._seed_dataset = dataset
    attach_replay_buffer(agent)
    if old_cleanup is not None:
        old_cleanup()  # the previous buffer's memmap folder
