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
from tensordict import NonTensorData, TensorDict

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent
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
    g = torch.Generator().manual_seed(0)
    obs = torch.randint(0, 256, (n, *SHAPE), dtype=torch.uint8, generator=g)
    return TransitionDataset.from_tensors(
        obs=obs,
        action=torch.rand(n, 1, generator=g) * 4 - 2,
        next_obs=obs.roll(1, 0),
        observation_space=gym.spaces.Box(0, 255, SHAPE, np.uint8),
        action_space=BOX,
        env_id="ccmbrl/PixelPendulum-v1",
    )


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
    env = gym.make("ccmbrl/PixelPendulum-v1", max_episode_steps=16)
    agent = MPCAgent(
        "E2C",
        env,
        beta=0.5,
        planner="cem",
        horizon=2,
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
        seed=0,
        device="cpu",
    )
    path = tmp_path_factory.mktemp("agent") / "mpc.zip"
    agent.save(path)
    return path


def _with_evil_data(src: Path, dst: Path, marker: Path) -> None:
    """Copy an agent zip, replacing the pickled ``policy_class`` in ``data`` by the payload."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            content = zin.read(info.filename)
            if info.filename == "data":
                data = json.loads(content)
                data["policy_class"][":serialized:"] = base64.b64encode(
                    cloudpickle.dumps(Payload(marker))
                ).decode()
                content = json.dumps(data).encode()
            zout.writestr(info.filename, content)


def test_safe_agent_load_never_unpickles(agent_zip, tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.zip"
    _with_evil_data(agent_zip, evil, marker)
    agent = MPCAgent.load(evil, safe=True, device="cpu")
    assert not marker.exists(), "MPCAgent.load(safe=True) ran code from the zip"
    # the agent it rebuilt from JSON and weights-only tensors is the saved one
    reference = MPCAgent.load(agent_zip, device="cpu")
    assert agent.beta == reference.beta == 0.5 and agent.horizon == 2
    assert agent.observation_space == reference.observation_space
    assert agent.action_space == reference.action_space
    np.testing.assert_array_equal(agent.goal_state, reference.goal_state)
    for (k, v), (k2, v2) in zip(
        agent.policy.state_dict().items(), reference.policy.state_dict().items()
    ):
        assert k == k2 and torch.equal(v, v2)
    obs, _ = gym.make("ccmbrl/PixelPendulum-v1").reset(seed=1)
    start = np.array([True])
    np.testing.assert_array_equal(
        agent.predict(obs, episode_start=start, deterministic=True)[0],
        reference.predict(obs, episode_start=start, deterministic=True)[0],
    )


def test_safe_agent_load_needs_the_json_member(agent_zip, tmp_path):
    stripped = tmp_path / "sb3_only.zip"
    with zipfile.ZipFile(agent_zip) as zin, zipfile.ZipFile(stripped, "w") as zout:
        for info in zin.infolist():
            if info.filename != "ccmbrl_agent.json":
                zout.writestr(info.filename, zin.read(info.filename))
    with pytest.raises(ValueError, match="safe=False only if you trust the file"):
        MPCAgent.load(stripped, safe=True)


def test_safe_agent_load_refuses_pickled_tensor_members(agent_zip, tmp_path):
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
        MPCAgent.load(evil, safe=True)
    assert not marker.exists()


def test_agent_zip_json_member_describes_every_pickled_attribute(agent_zip):
    with zipfile.ZipFile(agent_zip) as z:
        member = json.loads(z.read("ccmbrl_agent.json"))
        data = json.loads(z.read("data"))
    pickled = {k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v}
    described = set(member["attributes"]) | {"policy_class", "lr_schedule"}
    assert pickled <= described and member["unsupported"] == []
    assert member["attributes"]["observation_space"]["space"] == space_to_json(
        gym.spaces.Box(0, 255, (2, 48, 48), np.uint8)
    )


def test_load_docstring_warns_about_unpickling():
    doc = MPCAgent.load.__doc__
    assert "unpickled" in doc and "safe=True" in doc and "trust" in doc


def test_e2c_file_is_not_mistaken_for_an_agent(tmp_path):
    path = E2C(SHAPE, 1).save(tmp_path / "m.pt")
    with pytest.raises(ValueError, match="WorldModel.load"):
        MPCAgent.load(path)
