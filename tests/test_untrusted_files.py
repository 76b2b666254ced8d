"""Issue 11, security: loading a dataset, a world model or an agent never runs code from the file.

Every crafted file here carries a pickle whose ``__reduce__`` would call ``os.system`` to create a
marker file; each test asserts that loading refuses the file (or ignores the pickle) and that the
marker was never created.
"""

from __future__ import annotations

import base64
import json
import os
import zipfile
from pathlib import Path

import cloudpickle
import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import tiny_agent_zip, tiny_dataset
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import CheckpointCallback
from stable_baselines3.common.save_util import load_from_zip_file
from tensordict import NonTensorData, TensorDict

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
from ccmbrl.agents.archive import _to_json
from ccmbrl.data import HEADER_NAME, TransitionDataset, space_to_json
from ccmbrl.models import E2C, WorldModel

SHAPE = (2, 16, 16)
BOX = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)


class Payload:
    """Unpickling this object runs a shell command (what an attacker would put in a file)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _tiny(n: int = 8) -> TransitionDataset:
    return tiny_dataset(n, env_id="ccmbrl/PixelPendulum-v1")


def _v1_header(ds: TransitionDataset) -> dict:
    """A header as ccmbrl's first dataset format wrote it (flat folder, tensordict layout)."""
    header = ds._header()
    header["format_version"] = 1
    return header


# -- datasets ------------------------------------------------------------------------------------
def test_dataset_with_pickled_extra_entry_is_refused_and_never_runs(tmp_path):
    """The issue's exact attack: a dataset folder with one extra non-tensor (pickled) entry."""
    marker = tmp_path / "pwned"
    ds = _tiny()
    folder = tmp_path / "evil_ds"
    td = TensorDict({k: v for k, v in ds.td.items()}, batch_size=[len(ds)])
    td["extra"] = NonTensorData(Payload(marker), batch_size=[len(ds)])
    td.memmap(prefix=folder)  # tensordict pickles the non-tensor entry to extra/other.pickle
    assert (folder / "extra" / "other.pickle").is_file()
    (folder / HEADER_NAME).write_text(json.dumps(_v1_header(ds)))  # the header omits "extra"
    with pytest.raises(ValueError, match="'extra'.*never unpickles"):
        TransitionDataset.load(folder)
    assert not marker.exists(), "loading the dataset ran code from the folder"


def test_dataset_version_folder_with_a_pickle_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = _tiny().save(tmp_path / "ds")
    data_dir = json.loads((path / HEADER_NAME).read_text())["data_dir"]
    torch.save({"x": Payload(marker)}, path / data_dir / "reward.pickle")
    with pytest.raises(ValueError, match="'reward.pickle'"):
        TransitionDataset.load(path)
    assert not marker.exists()


def test_dataset_array_file_holding_a_pickle_is_never_unpickled(tmp_path):
    """An array file replaced by a pickle of the right size is read as raw bytes, then refused."""
    marker = tmp_path / "pwned"
    path = _tiny().save(tmp_path / "ds")
    header = json.loads((path / HEADER_NAME).read_text())
    file = path / header["data_dir"] / "action.memmap"
    evil = cloudpickle.dumps(Payload(marker))
    size = file.stat().st_size
    file.write_bytes(evil[:size].ljust(size, b"\0"))
    with pytest.raises(ValueError, match="checksum"):
        TransitionDataset.load(path)
    assert not marker.exists()


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda h: h["arrays"]["obs"].update(dtype="foo"), "dtype='foo'"),
        (lambda h: h.update(data_dir="../elsewhere"), "data_dir='../elsewhere'"),
        (lambda h: h["arrays"]["obs"].update(shape=[8, "2", 16, 16]), "does not fit"),
    ],
)
def test_dataset_header_names_only_known_arrays_dtypes_and_folders(tmp_path, change, match):
    path = _tiny().save(tmp_path / "ds")
    header = json.loads((path / HEADER_NAME).read_text())
    change(header)
    (path / HEADER_NAME).write_text(json.dumps(header))
    with pytest.raises(ValueError, match=match):
        TransitionDataset.load(path)


def test_dataset_folder_with_an_unknown_top_level_entry_is_refused(tmp_path):
    path = _tiny().save(tmp_path / "ds")
    (path / "meta.json").write_text("{}")
    with pytest.raises(ValueError, match="unexpected entry 'meta.json'"):
        TransitionDataset.load(path)


# -- world models ----------------------------------------------------------------------------------
def test_world_model_load_refuses_pickled_objects_without_advising_weights_only_false(tmp_path):
    marker = tmp_path / "pwned"
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "ccmbrl.world_model/1", "class": Payload(marker)}, foreign)
    with pytest.raises(ValueError, match="never unpickles") as info:
        WorldModel.load(foreign)
    assert "weights_only=False" not in str(info.value)
    assert str(foreign) in str(info.value)
    assert not marker.exists()


# -- agents ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def agent_zip(tmp_path_factory) -> Path:
    return tiny_agent_zip(tmp_path_factory.mktemp("agent") / "mpc.zip", beta=0.5)


def _rewrite_data(src: Path, dst: Path, edit) -> None:
    """Copy an agent zip, passing its ``data`` JSON through ``edit`` (which changes it in place)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            content = zin.read(info.filename)
            if info.filename == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            zout.writestr(info.filename, content)


def _pickled(marker: Path) -> dict:
    """A ``data`` entry as SB3's ``data_to_json`` writes a pickled attribute: here, the payload."""
    payload = base64.b64encode(cloudpickle.dumps(Payload(marker))).decode()
    return {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": payload}


def _with_evil_data(src: Path, dst: Path, marker: Path, key: str = "observation_space") -> None:
    """Copy an agent zip, replacing the ``data`` entry ``key`` by a pickled payload."""
    _rewrite_data(src, dst, lambda data: data.__setitem__(key, _pickled(marker)))


def _same_agent(agent: MPCAgent, reference: MPCAgent) -> None:
    assert agent.beta == reference.beta and agent.horizon == reference.horizon
    assert agent.observation_space == reference.observation_space
    assert agent.action_space == reference.action_space
    np.testing.assert_array_equal(agent.goal_state, reference.goal_state)
    for (k, v), (k2, v2) in zip(
        agent.policy.state_dict().items(), reference.policy.state_dict().items(), strict=True
    ):
        assert k == k2 and torch.equal(v, v2)
    obs, _ = gym.make("ccmbrl/PixelPendulum-v1").reset(seed=1)
    start = np.array([True])
    np.testing.assert_array_equal(
        agent.predict(obs, episode_start=start, deterministic=True)[0],
        reference.predict(obs, episode_start=start, deterministic=True)[0],
    )


def test_agent_zip_holds_no_pickle_and_is_sb3s_layout(agent_zip):
    with zipfile.ZipFile(agent_zip) as z:
        names = set(z.namelist())
        data = json.loads(z.read("data"))
    assert names == {
        "data",
        "policy.pth",
        "pytorch_variables.pth",
        "_stable_baselines3_version",
        "system_info.txt",
        "world_model.pt",
    }
    assert not [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    assert data["observation_space"][":ccmbrl:"]["space"] == space_to_json(
        gym.spaces.Box(0, 255, (2, 48, 48), np.uint8)
    )
    assert data["policy_class"] == "MPCPolicy" and "lr_schedule" not in data
    assert data["ccmbrl_format"] == "ccmbrl.MPCAgent/3"
    # the world model is stored once, in its own checkpoint format, not in data or policy.pth
    assert "world_model_config" not in data and "world_model_class" not in data
    # SB3's own reader takes it (weights-only tensors, JSON data)
    sb3_data, params, _ = load_from_zip_file(agent_zip, device="cpu")
    assert sb3_data["beta"] == 0.5 and set(params["policy"]) == {
        "goal_obs",
        "_cost.goal",
        "_cost.Q",
        "_cost.R",
    }


@pytest.mark.parametrize("how", ["path", "path+env", "safe=False"])
def test_agent_load_with_every_default_never_unpickles(agent_zip, tmp_path, how):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _with_evil_data(agent_zip, evil, marker)
    with pytest.raises(ValueError, match=r"pickled entries \['observation_space'\].*allow_pickle"):
        if how == "path":
            MPCAgent.load(evil)
        elif how == "path+env":
            MPCAgent.load(evil, env=gym.make("ccmbrl/PixelPendulum-v1"))
        else:  # the old opt-in no longer unpickles
            with pytest.warns(DeprecationWarning, match="safe=False.*ignored"):
                MPCAgent.load(evil, safe=False)
    assert not marker.exists(), f"MPCAgent.load ({how}) ran code from the zip"


def test_pickle_in_a_rebuilt_entry_is_dropped_unread(agent_zip, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _with_evil_data(agent_zip, evil, marker, key="policy_class")
    agent = MPCAgent.load(evil, device="cpu")
    assert not marker.exists(), "MPCAgent.load ran code from the zip"
    _same_agent(agent, MPCAgent.load(agent_zip, device="cpu"))


def test_checkpoint_callback_zip_loads_safely(tmp_path):
    env = gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=8)
    agent = MPCAgent(
        "E2C", env, planner="random", planner_kwargs=dict(num_samples=4), horizon=2,
        learning_starts=100, seed=0, device="cpu",
    )  # fmt: skip
    checkpoint = CheckpointCallback(save_freq=8, save_path=str(tmp_path), name_prefix="c")
    with pytest.warns(UserWarning, match="never trained"):  # random actions: enough here
        agent.learn(8, callback=checkpoint)
    ckpt = tmp_path / "c_8_steps.zip"
    with zipfile.ZipFile(ckpt) as z:
        assert ":serialized:" not in z.read("data").decode()
    assert MPCAgent.load(ckpt, env=env).num_timesteps == 8
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _with_evil_data(ckpt, evil, marker, key="action_space")
    with pytest.raises(ValueError, match="allow_pickle=True"):
        MPCAgent.load(evil, env=env)
    assert not marker.exists()


def test_sb3_pickled_zip_needs_the_explicit_opt_in(tmp_path):
    env = gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=8)
    agent = MPCAgent("E2C", env, planner="random", planner_kwargs=dict(num_samples=4),
                     horizon=2, beta=0.25, seed=0, device="cpu")  # fmt: skip
    old = tmp_path / "sb3.zip"
    BaseAlgorithm.save(agent, old)  # SB3's own save: cloudpickles spaces, classes, plugins
    with pytest.raises(ValueError, match="allow_pickle=True") as err:
        MPCAgent.load(old, env=env)
    assert "observation_space" in str(err.value) and "trust" in str(err.value)
    loaded = MPCAgent.load(old, env=env, allow_pickle=True)  # our own file: trusted
    _same_agent(loaded, agent)
    assert loaded.plugins[0].beta == 0.25
    # re-saved, it needs no opt-in any more
    loaded.save(tmp_path / "resaved.zip")
    _same_agent(MPCAgent.load(tmp_path / "resaved.zip"), agent)


def test_previous_format_with_json_member_loads_without_unpickling(tmp_path):
    """Zips of the previous ccmbrl format: SB3's pickles plus a ccmbrl_agent.json of JSON forms."""
    env = gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=8)
    agent = MPCAgent("E2C", env, planner="random", planner_kwargs=dict(num_samples=4),
                     horizon=2, beta=0.5, seed=0, device="cpu")  # fmt: skip
    old, evil, marker = tmp_path / "old.zip", tmp_path / "evil.zip", tmp_path / "pwned"
    BaseAlgorithm.save(agent, old)
    with zipfile.ZipFile(old) as z:
        data = json.loads(z.read("data"))
    pickled = [k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v]
    assert {"observation_space", "plugins", "goal_obs"} <= set(pickled)
    attributes = {
        k: _to_json(getattr(agent, k)) for k in pickled if k not in ("policy_class", "lr_schedule")
    }
    member = {"format": "ccmbrl.MPCAgent/1", "attributes": attributes, "unsupported": []}
    with zipfile.ZipFile(old, "a") as z:
        z.writestr("ccmbrl_agent.json", json.dumps(member))
    for key in ("observation_space", "policy_class"):  # described or rebuilt: never read
        _with_evil_data(old, evil, marker, key=key)
        _same_agent(MPCAgent.load(evil, env=env), agent)
        assert not marker.exists()


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("learning_starts", -5, "learning_starts=-5 must be an integer >= 0"),
        ("tensorboard_log", 5, "tensorboard_log=5 must be a folder path"),
        ("beta", "lots", "beta='lots' is not a number"),
        ("base_env_id", "CartPole-v1", "trained on 'CartPole-v1' but the env is 'Pendulum-v1'"),
        ("num_timesteps", -1, "num_timesteps=-1 must be a whole number"),
    ],
)
def test_loaded_arguments_pass_the_constructor_checks(agent_zip, tmp_path, key, value, message):
    edited = tmp_path / "edited.zip"
    _rewrite_data(agent_zip, edited, lambda data: data.__setitem__(key, value))
    with pytest.raises(ValueError, match=message):
        MPCAgent.load(edited, env=gym.make("ccmbrl/PixelPendulum-v1"))


def test_agent_load_refuses_pickled_tensor_members(agent_zip, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil_pth.zip"
    with zipfile.ZipFile(agent_zip) as zin, zipfile.ZipFile(evil, "w") as zout:
        for info in zin.infolist():
            content = zin.read(info.filename)
            if info.filename == "pytorch_variables.pth":
                tmp = tmp_path / "pv.pth"
                torch.save({"x": Payload(marker)}, tmp)
                content = tmp.read_bytes()
            zout.writestr(info.filename, content)
    with pytest.raises(ValueError, match="pytorch_variables.pth.*never unpickles"):
        MPCAgent.load(evil)
    assert not marker.exists()


def test_e2c_file_is_not_mistaken_for_an_agent(tmp_path):
    path = E2C(SHAPE, 1).save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="WorldModel.load"):
        MPCAgent.load(path)
