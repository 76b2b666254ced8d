"""Saving and loading MPCAgent zips: atomic writes, clear errors, and a load that never unpickles.

SB3's zip keeps an agent's attributes in its ``data`` member as JSON, except those JSON cannot hold
(spaces, arrays, classes, plugins), which it stores cloudpickled — and ``BaseAlgorithm.load``
unpickles them, so a crafted zip can run code. :func:`save_agent` adds a ``ccmbrl_agent.json``
member with a JSON form of each of those; :func:`load_agent_safely` rebuilds the agent from the
plain JSON entries, that member and ``policy.pth`` (read with ``torch.load(weights_only=True)``),
and never unpickles anything.
"""

from __future__ import annotations

import collections
import io
import json
import os
import zipfile
import zlib
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.save_util import recursive_setattr
from stable_baselines3.common.utils import check_for_correct_spaces

from ccmbrl._atomic import atomic_path
from ccmbrl.agents._setup import env_base_id
from ccmbrl.data import space_from_json, space_to_json
from ccmbrl.losses import ControllabilityLoss
from ccmbrl.models.base import MODELS, WorldModel

#: The zip member holding the JSON form of the attributes SB3 would pickle.
MEMBER = "ccmbrl_agent.json"
FORMAT = "ccmbrl.MPCAgent/1"
REQUIRED_MEMBERS = ("data", "policy.pth")
#: Attributes a safe load may drop: rebuilt by ``_setup_model`` or reset before the next learn.
_IGNORABLE = {
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "lr_schedule",
    "ep_success_buffer",
    "policy_class",
}
_NUMERIC_KINDS = "biuf"


# -- paths and zip checks ----------------------------------------------------------------------
def zip_path(path: str | os.PathLike, reading: bool) -> Path:
    """The file SB3 reads or writes for ``path``: ``.zip`` added when there is no suffix."""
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
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError) as e:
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
    return {
        "type": "ControllabilityLoss",
        "beta": "auto" if plugin.auto else plugin.beta,
        "criterion": plugin.criterion,
        "jacobian": plugin.jacobian,
        "eps": plugin.eps,
        "target": plugin.target,
        "beta_lr": plugin.beta_lr,
        "beta_init": plugin.beta if plugin.auto else 0.0,
        "beta_max": plugin.beta_max,
    }


def _to_json(value: Any) -> dict[str, Any] | None:
    """A JSON form of an attribute SB3 would pickle, or ``None`` when there is none."""
    if isinstance(value, gym.Space):
        try:
            return {"kind": "space", "space": space_to_json(value)}
        except TypeError:
            return None
    if isinstance(value, np.ndarray) and value.dtype.kind in _NUMERIC_KINDS:
        return {"kind": "ndarray", "dtype": value.dtype.name, "data": value.tolist()}
    if isinstance(value, np.generic) and value.dtype.kind in _NUMERIC_KINDS:
        return {"kind": "scalar", "dtype": value.dtype.name, "data": value.item()}
    if isinstance(value, type) and issubclass(value, WorldModel):
        name = next((k for k, v in MODELS.items() if v is value), None)
        return None if name is None else {"kind": "world_model_class", "name": name}
    if isinstance(value, list) and all(_plugin_json(p) is not None for p in value):
        return {"kind": "plugins", "plugins": [_plugin_json(p) for p in value]}
    if isinstance(value, collections.deque):
        try:
            return {
                "kind": "deque",
                "maxlen": value.maxlen,
                "items": json.loads(json.dumps(list(value))),
            }
        except (TypeError, ValueError):
            return None
    return None


def _from_json(form: dict[str, Any]) -> Any:
    kind = form.get("kind")
    if kind == "space":
        return space_from_json(form["space"])
    if kind in ("ndarray", "scalar"):
        dtype = np.dtype(str(form["dtype"]))
        if dtype.kind not in _NUMERIC_KINDS:
            raise ValueError(f"dtype {dtype} is not numeric")
        arr = np.asarray(form["data"], dtype=dtype)
        return arr if kind == "ndarray" else arr[()]
    if kind == "world_model_class":
        if form["name"] not in MODELS:
            raise ValueError(f"unknown world model {form['name']!r}; known: {sorted(MODELS)}")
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
        return collections.deque(form["items"], maxlen=form["maxlen"])
    raise ValueError(f"unknown kind {kind!r}")


def _is_plain(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


def agent_json(agent: Any) -> dict[str, Any]:
    """The ``ccmbrl_agent.json`` member: a JSON form of every attribute SB3 would pickle.

    :param agent: the agent being saved
    :return: ``{"format", "attributes": {name: form}, "unsupported": [names]}``
    """
    excluded = set(agent._excluded_save_params())
    state_dicts, torch_vars = agent._get_torch_save_params()
    excluded |= {name.split(".")[0] for name in [*state_dicts, *(torch_vars or [])]}
    forms, unsupported = {}, []
    for key, value in agent.__dict__.items():
        if key in excluded or key in _IGNORABLE or _is_plain(value):
            continue
        form = _to_json(value)
        if form is not None:
            forms[key] = form
        else:
            unsupported.append(key)
    return {"format": FORMAT, "attributes": forms, "unsupported": sorted(unsupported)}


def save_agent(agent: Any, sb3_save: Any, path: Any, exclude: Any, include: Any) -> None:
    """SB3's ``save`` into a temporary file renamed onto ``path``, plus the JSON member.

    :param agent: the agent
    :param sb3_save: ``BaseAlgorithm.save`` bound to the agent
    :param path: destination path (``.zip`` added without a suffix) or a writable file object
    :param exclude: SB3's ``exclude``
    :param include: SB3's ``include``
    """
    member = json.dumps(agent_json(agent))
    if hasattr(path, "write"):
        buf = io.BytesIO()
        sb3_save(buf, exclude=exclude, include=include)
        with zipfile.ZipFile(buf, "a", compression=zipfile.ZIP_DEFLATED) as z:
            z.writestr(MEMBER, member)
        path.write(buf.getvalue())
        return
    target = zip_path(path, reading=False)
    if target.is_dir():
        raise ValueError(f"{str(target)!r} is a folder: pass a file name for the agent zip")
    with atomic_path(target, suffix=".zip") as tmp:
        sb3_save(tmp, exclude=exclude, include=include)
        with zipfile.ZipFile(tmp, "a", compression=zipfile.ZIP_DEFLATED) as z:
            z.writestr(MEMBER, member)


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
    env, and name the spaces the agent was built for when SB3 refuses the env's."""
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


# -- the safe load ------------------------------------------------------------------------------
def load_agent_safely(
    cls: Any,
    path: Any,
    env: Any = None,
    device: torch.device | str = "auto",
    force_reset: bool = True,
    **kwargs: Any,
) -> Any:
    """Rebuild an agent from its zip without unpickling: JSON data plus weights-only tensors.

    :param cls: the agent class
    :param path: the zip (path or seekable file object)
    :param env: env to run on (its spaces must match)
    :param device: torch device
    :param force_reset: reset the env before the next ``learn``
    :param kwargs: attributes to override after loading
    :return: the agent
    """
    from ccmbrl.agents.policy import MPCPolicy

    check_agent_zip(path)
    label = repr(path) if hasattr(path, "read") else repr(str(zip_path(path, reading=True)))
    source = path if hasattr(path, "read") else zip_path(path, reading=True)
    with zipfile.ZipFile(source) as z:
        names = set(z.namelist())
        if MEMBER not in names:
            raise ValueError(
                f"{label} has no {MEMBER} member (saved by another ccmbrl version or by SB3 "
                "itself), so it can only be loaded by unpickling: re-save it with this version, "
                "or pass safe=False only if you trust the file"
            )
        try:
            data = json.loads(z.read("data"))
            extra = json.loads(z.read(MEMBER))
        except (ValueError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{label} has a damaged JSON member ({e}): use an intact copy"
            ) from None
        params = {}
        for member in sorted(n for n in names if n.endswith(".pth")):
            try:
                with z.open(member) as f:
                    obj = torch.load(io.BytesIO(f.read()), map_location="cpu", weights_only=True)
            except Exception as e:  # noqa: BLE001  (pickle refusals, damaged tensors)
                detail = type(e).__name__
                raise ValueError(
                    f"{label}: member {member!r} is not a plain tensor file ({detail}); ccmbrl "
                    "never unpickles it: use an intact file written by MPCAgent.save"
                ) from None
            params[member[: -len(".pth")]] = obj
    if not isinstance(data, dict) or not isinstance(extra, dict) or extra.get("format") != FORMAT:
        raise ValueError(f"{label}: {MEMBER} is not a {FORMAT} description: use MPCAgent.save")
    unsupported = [k for k in extra.get("unsupported", []) if k not in kwargs]
    if unsupported:
        raise ValueError(
            f"{label} was saved with attributes that have no JSON form ({unsupported}: e.g. a "
            "custom plugin or a learning-rate schedule), which only unpickling restores: pass "
            "them as keyword arguments, or safe=False only if you trust the file"
        )
    plain = {k: v for k, v in data.items() if not (isinstance(v, dict) and ":serialized:" in v)}
    try:
        decoded = {k: _from_json(form) for k, form in extra.get("attributes", {}).items()}
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{label}: {MEMBER} is damaged ({e}): use an intact copy") from None
    plain.update(decoded)
    if isinstance(plain.get("policy_kwargs"), dict):
        plain["policy_kwargs"].pop("device", None)  # as SB3's load: the device is ours
    if "observation_space" not in plain or "action_space" not in plain:
        raise ValueError(f"{label} lacks the observation and action spaces: use MPCAgent.save")
    if env is not None:
        env = cls._wrap_env(env, plain.get("verbose", 0))
        check_for_correct_spaces(env, plain["observation_space"], plain["action_space"])
        if force_reset:
            plain["_last_obs"] = None
        plain["n_envs"] = env.num_envs
    agent = cls(policy=MPCPolicy, env=env, device=device, _init_setup_model=False)
    # only attributes a fresh agent has (and the spaces an env would have set): a crafted file
    # cannot add others
    known = set(agent.__dict__) | {"observation_space", "action_space", "n_envs"}
    agent.__dict__.update({k: v for k, v in plain.items() if k in known})
    agent.__dict__.update(kwargs)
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
#: ``MPCAgent.load`` arguments that only SB3's unpickling load uses.
_SB3_ONLY = ("custom_objects", "print_system_info")


def load_agent(cls: Any, sb3_load: Any, path: Any, safe: bool, **kwargs: Any) -> Any:
    """``MPCAgent.load``: check the zip, load it (:func:`load_agent_safely` when ``safe``, else
    ``sb3_load``: SB3's unpickling ``BaseAlgorithm.load`` bound to ``cls``), explain a space
    mismatch, and refuse an env of another base env.

    :param kwargs: ``load``'s other arguments (``env``, ``device``, ``force_reset``, SB3's
        ``custom_objects`` and ``print_system_info``, the attributes to override)
    :return: the loaded agent
    """
    check_agent_zip(path)
    env = kwargs.get("env")
    try:
        if safe:
            agent = load_agent_safely(
                cls, path, **{k: v for k, v in kwargs.items() if k not in _SB3_ONLY}
            )
        else:
            agent = sb3_load(path, **kwargs)
    except ValueError as err:
        if "spaces do not match" not in str(err):
            raise
        raise ValueError(
            f"cannot load {path!r} onto this env: {err}. Pass an env with the spaces the agent "
            "was trained on (same pixel env id, size and frames), or env=None to predict only"
        ) from err
    if env is not None:
        check_env_id(agent.base_env_id, env, f"load {str(path)!r} onto")
    return agent
