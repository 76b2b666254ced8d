"""The agent's zip (AgentArchive), its plugins' self-serialisation and its env facts.

The world model is stored as a ``world_model.pt`` member in its own checkpoint format; zips of
format 2 (the layout before it, ``tests/helpers.format2_agent_zip``) still load, to the same
weights and the same actions.
"""

from __future__ import annotations

import dataclasses
import io
import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import format2_agent_zip, tiny_agent_zip
from stable_baselines3.common.vec_env import DummyVecEnv

import ccmbrl  # noqa: F401
from ccmbrl.agents import MPCAgent, register_plugin
from ccmbrl.agents.archive import WORLD_MODEL_MEMBER, AgentArchive
from ccmbrl.agents.facts import env_facts, goal_view
from ccmbrl.losses import PLUGINS, ControllabilityLoss
from ccmbrl.models import E2C, WorldModel
from ccmbrl.planning import resolve_horizon

PIXEL = "ccmbrl/PixelPendulum-v1"


def _mlp_agent_zip(path: Path) -> Path:
    agent = MPCAgent(
        "MLP", "Pendulum-v1", planner="cem", horizon=3, seed=0, device="cpu",
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
    )  # fmt: skip
    agent.save(path)
    return path


def _actions(agent: MPCAgent, env_id: str, steps: int = 3) -> np.ndarray:
    """The agent's actions along one seeded episode start (the first step resets the planner)."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=1)
    out = []
    for i in range(steps):
        action, _ = agent.predict(obs, episode_start=np.array([i == 0]), deterministic=True)
        out.append(np.asarray(action))
        obs, *_ = env.step(action)
    return np.stack(out)


def _same_weights(a: MPCAgent, b: MPCAgent) -> None:
    sa, sb = a.policy.state_dict(), b.policy.state_dict()
    assert list(sa) == list(sb)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def _rewrite(src: Path, dst: Path, member: str, edit) -> None:
    """Copy a zip, replacing ``member``'s bytes by ``edit(bytes)`` (``None``: drop it)."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            content = zin.read(info.filename)
            if info.filename == member:
                content = edit(content)
            if content is not None:
                zout.writestr(info.filename, content)


@pytest.fixture(scope="module")
def agent_zip(tmp_path_factory) -> Path:
    return tiny_agent_zip(tmp_path_factory.mktemp("archive") / "mpc.zip", beta=0.5)


# -- old zips --------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["e2c", "mlp"])
def test_format2_zip_loads_to_the_same_weights_and_actions(tmp_path, kind):
    if kind == "e2c":
        new, env_id = tiny_agent_zip(tmp_path / "new.zip", beta=0.5), PIXEL
    else:
        new, env_id = _mlp_agent_zip(tmp_path / "new.zip"), "Pendulum-v1"
    old = format2_agent_zip(new, tmp_path / "old.zip")
    with zipfile.ZipFile(old) as z:
        assert WORLD_MODEL_MEMBER not in z.namelist()
        assert json.loads(z.read("data"))["ccmbrl_format"] == "ccmbrl.MPCAgent/2"
    from_new, from_old = MPCAgent.load(new, device="cpu"), MPCAgent.load(old, device="cpu")
    _same_weights(from_old, from_new)
    assert type(from_old.world_model) is type(from_new.world_model)
    assert from_old.world_model_config == from_new.world_model_config
    assert [p.config() for p in from_old.plugins] == [p.config() for p in from_new.plugins]
    actions = _actions(from_new, env_id)
    np.testing.assert_array_equal(_actions(from_old, env_id), actions)
    # re-saved, an old zip is of today's format, and acts the same again
    from_old.save(tmp_path / "resaved.zip")
    with zipfile.ZipFile(tmp_path / "resaved.zip") as z:
        assert WORLD_MODEL_MEMBER in z.namelist()
    np.testing.assert_array_equal(
        _actions(MPCAgent.load(tmp_path / "resaved.zip"), env_id), actions
    )


def test_predict_is_the_same_before_and_after_save_and_load(tmp_path):
    agent = MPCAgent(
        "MLP", "Pendulum-v1", planner="cem", horizon=3, seed=3, device="cpu",
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=2),
    )  # fmt: skip
    before = _actions(agent, "Pendulum-v1", steps=4)
    agent.save(tmp_path / "a.zip")
    after = _actions(MPCAgent.load(tmp_path / "a.zip", device="cpu"), "Pendulum-v1", steps=4)
    np.testing.assert_array_equal(after, before)


# -- the world model's own member ----------------------------------------------------------------
def test_world_model_member_is_a_world_model_checkpoint(agent_zip, tmp_path):
    agent = MPCAgent.load(agent_zip, device="cpu")
    with zipfile.ZipFile(agent_zip) as z:
        (tmp_path / "m.pt").write_bytes(z.read(WORLD_MODEL_MEMBER))
        policy = torch.load(io.BytesIO(z.read("policy.pth")), weights_only=True)
    model = WorldModel.load(tmp_path / "m.pt")  # the file WorldModel.save writes
    assert isinstance(model, E2C) and model.config() == agent.world_model_config
    for k, v in model.state_dict().items():
        assert torch.equal(v, agent.world_model.state_dict()[k])
    assert not [k for k in policy if k.startswith("world_model.")]  # stored once


def test_tampered_world_model_fails_its_checksum(agent_zip, tmp_path):
    def tamper(content: bytes) -> bytes:
        payload = torch.load(io.BytesIO(content), weights_only=True)
        name = next(iter(payload["state_dict"]))
        payload["state_dict"][name] = payload["state_dict"][name] + 1.0  # checksum kept
        buf = io.BytesIO()
        torch.save(payload, buf)
        return buf.getvalue()

    _rewrite(agent_zip, tmp_path / "bad.zip", WORLD_MODEL_MEMBER, tamper)
    with pytest.raises(ValueError, match=r"bad.zip/world_model.pt' fails its checksum"):
        MPCAgent.load(tmp_path / "bad.zip")


def test_zip_without_its_world_model_member_is_named(agent_zip, tmp_path):
    _rewrite(agent_zip, tmp_path / "partial.zip", WORLD_MODEL_MEMBER, lambda content: None)
    with pytest.raises(ValueError, match=r"lacks the zip member\(s\) \['world_model.pt'\]"):
        MPCAgent.load(tmp_path / "partial.zip")


def test_world_model_entries_in_policy_pth_are_refused(agent_zip, tmp_path):
    def add_entry(content: bytes) -> bytes:
        state = torch.load(io.BytesIO(content), weights_only=True)
        buf = io.BytesIO()
        torch.save({**state, "world_model.extra": torch.zeros(1)}, buf)
        return buf.getvalue()

    _rewrite(agent_zip, tmp_path / "edited.zip", "policy.pth", add_entry)
    with pytest.raises(ValueError, match="'world_model.extra'.*belong in world_model.pt"):
        MPCAgent.load(tmp_path / "edited.zip")


def test_newer_format_is_refused_with_the_fix(agent_zip, tmp_path):
    def newer(content: bytes) -> bytes:
        return json.dumps({**json.loads(content), "ccmbrl_format": "ccmbrl.MPCAgent/10"}).encode()

    _rewrite(agent_zip, tmp_path / "newer.zip", "data", newer)
    with pytest.raises(ValueError, match="'ccmbrl.MPCAgent/10', newer.*upgrade ccmbrl"):
        MPCAgent.load(tmp_path / "newer.zip")


def test_world_model_cannot_be_replaced_at_load(agent_zip):
    with pytest.raises(ValueError, match=r"world_model.pt.*\['world_model_config'\].*drop"):
        MPCAgent.load(agent_zip, world_model_config={"latent_dim": 3})


def test_set_parameters_reads_an_agent_zip(agent_zip):
    reference = MPCAgent.load(agent_zip, device="cpu")
    agent = MPCAgent(
        "E2C",
        gym.make(PIXEL, max_episode_steps=16),
        planner="cem",
        horizon=2,
        seed=1,
        planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
        device="cpu",
    )  # fmt: skip (seed 1: other initial weights)
    mine, theirs = agent.world_model.state_dict(), reference.world_model.state_dict()
    assert any(not torch.equal(mine[k], theirs[k]) for k in mine)
    agent.set_parameters(str(agent_zip))
    _same_weights(agent, reference)


def test_archive_write_needs_the_world_model(tmp_path):
    with pytest.raises(ValueError, match="needs the world model"):
        AgentArchive(attributes={}, policy_state={}).write(tmp_path / "a.zip")
    assert not (tmp_path / "a.zip").exists()


# -- plugins that serialise themselves ---------------------------------------------------------
class _Scaled:
    """A plugin with its own config, rebuilt by from_config."""

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def __call__(self, model, batch, z):
        return torch.zeros(()), {}

    def config(self) -> dict:
        return {"scale": self.scale}

    @classmethod
    def from_config(cls, config: dict) -> _Scaled:
        plugin = cls(**config)
        plugin.rebuilt_by = "from_config"
        return plugin


def test_a_registered_plugin_is_saved_by_its_config(tmp_path):
    register_plugin(_Scaled, name="test_archive.Scaled")
    try:
        agent = MPCAgent(
            "E2C", gym.make(PIXEL, max_episode_steps=16), plugins=[_Scaled(0.25)], horizon=2,
            planner="cem", planner_kwargs=dict(num_samples=8, num_elites=2, iterations=1),
            seed=0, device="cpu",
        )  # fmt: skip
        agent.save(tmp_path / "a.zip")
        with zipfile.ZipFile(tmp_path / "a.zip") as z:
            form = json.loads(z.read("data"))["plugins"][":ccmbrl:"]["plugins"]
        assert form[0] == {"type": "test_archive.Scaled", "config": {"scale": 0.25}}
        loaded = MPCAgent.load(tmp_path / "a.zip")
        assert [type(p) for p in loaded.plugins] == [_Scaled, ControllabilityLoss]
        assert loaded.plugins[0].scale == 0.25 and loaded.plugins[0].rebuilt_by == "from_config"
    finally:
        PLUGINS.pop("test_archive.Scaled", None)
    with pytest.raises(ValueError, match=r"unknown plugin type 'test_archive.Scaled'.*register"):
        MPCAgent.load(tmp_path / "a.zip")


def test_register_plugin_refuses_what_it_cannot_store():
    with pytest.raises(TypeError, match="no config\\(\\) method|with a config\\(\\) method"):
        register_plugin(dict)
    with pytest.raises(ValueError, match="'ControllabilityLoss' is taken.*name="):
        register_plugin(_Scaled, name="ControllabilityLoss")
    assert PLUGINS["ControllabilityLoss"] is ControllabilityLoss


# -- env facts -------------------------------------------------------------------------------
def test_env_facts_of_a_pixel_and_a_state_env():
    pixel = env_facts(DummyVecEnv([lambda: gym.make(PIXEL)]))
    assert (pixel.base_env_id, pixel.pixel, pixel.default_model) == ("Pendulum-v1", True, "FrameAE")
    assert pixel.horizon == resolve_horizon(gym.make(PIXEL)) and pixel.task is not None
    assert pixel.observation_space == gym.make(PIXEL).observation_space
    state = env_facts(gym.make("Pendulum-v1"), horizon=7)
    assert (state.pixel, state.default_model, state.horizon) == (False, "MLP", 7)
    assert state.dt == pytest.approx(0.05)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.horizon = 3  # type: ignore[misc]


def test_goal_view_renders_on_a_copy_and_says_when_it_moved_the_env():
    copy = goal_view(DummyVecEnv([lambda: gym.make(PIXEL)]), None, seed=0, obs_dtype=np.uint8)
    assert not copy.moved_env and copy.obs.shape == gym.make(PIXEL).observation_space.shape
    np.testing.assert_array_equal(copy.state, [0.0, 0.0])  # the pendulum upright at rest
    itself = goal_view(gym.make(PIXEL), np.array([0.0, 0.0]), seed=0, obs_dtype=np.uint8)
    assert itself.moved_env
    np.testing.assert_array_equal(itself.obs, copy.obs)
    with pytest.raises(ValueError, match="no default goal state for 'FrozenLake-v1'.*goal_state="):
        goal_view(gym.make("FrozenLake-v1"), None, seed=0, obs_dtype=np.uint8)
