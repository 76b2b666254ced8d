"""Tests of ccmbrl.data: collect(), TransitionDataset, save/load, space JSON helpers."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.memmap import MemoryMappedTensor

import ccmbrl  # noqa: F401
from ccmbrl.data import (
    HEADER_NAME,
    TransitionDataset,
    collect,
    space_from_json,
    space_to_json,
)
from ccmbrl.envs import BUILTIN_PIXEL_ENVS, RENDERERS, get_env_record, register_pixel_env

IDS = list(BUILTIN_PIXEL_ENVS)


@pytest.fixture(scope="module")
def pendulum_ds() -> TransitionDataset:
    return collect("ccmbrl/PixelPendulum-v1", 300, seed=0)


@pytest.mark.parametrize("env_id", IDS)
def test_uniform_shapes_dtypes_and_frames(env_id):
    base_id, size = BUILTIN_PIXEL_ENVS[env_id]
    ds = collect(env_id, 40, seed=1)
    env = gym.make(env_id)
    frames = get_env_record(base_id).frames
    assert len(ds) == 40 and ds.env_id == env_id
    assert ds.obs.shape == ds.next_obs.shape == (40, frames, *size) and ds.obs.dtype == torch.uint8
    assert ds.state.dtype == ds.next_state.dtype == torch.float64
    assert ds.reward.dtype == torch.float32 and ds.terminated.dtype == torch.bool
    if isinstance(env.action_space, gym.spaces.Discrete):
        assert ds.action.dtype == torch.int64 and ds.action.shape == (40,)
    else:
        assert ds.action.dtype == torch.float32 and ds.action.shape == (40, 1)
    assert torch.equal(ds.next_obs[:, :-1], ds.obs[:, 1:])  # every frame moves one slot down
    render = RENDERERS[base_id]
    for i in range(3):
        np.testing.assert_array_equal(ds.obs[i, -1].numpy(), render(ds.state[i].numpy(), size))
        np.testing.assert_array_equal(
            ds.next_obs[i, -1].numpy(), render(ds.next_state[i].numpy(), size)
        )
    assert ds.observation_space == env.observation_space and ds.action_space == env.action_space


@pytest.mark.parametrize("env_id", IDS)
def test_uniform_transitions_agree_exactly_with_base_env(env_id):
    base_id, _ = BUILTIN_PIXEL_ENVS[env_id]
    ds = collect(env_id, 30, seed=2)
    base = gym.make(base_id).unwrapped
    base.reset(seed=0)
    for i in range(len(ds)):
        base.state = ds.state[i].numpy().copy()
        if hasattr(base, "steps_beyond_terminated"):
            base.steps_beyond_terminated = None
        a = ds.action[i].numpy()
        _, r, term, _, _ = base.step(int(a) if a.ndim == 0 else a)
        np.testing.assert_array_equal(np.asarray(base.state, np.float64), ds.next_state[i].numpy())
        assert np.float32(r) == ds.reward[i].item() and bool(term) == ds.terminated[i].item()


def test_uniform_pendulum_covers_the_box(pendulum_ds):
    s = pendulum_ds.state.numpy()
    assert np.abs(s[:, 1]).max() <= 8.0  # Pendulum clips its speed
    assert s[:, 0].min() < -2.0 and s[:, 0].max() > 2.0
    assert pendulum_ds.meta["sampler"] == "uniform" and pendulum_ds.meta["seed"] == 0


def test_same_seed_same_data_other_seed_other_data(pendulum_ds):
    again = collect("ccmbrl/PixelPendulum-v1", 300, seed=0)
    other = collect("ccmbrl/PixelPendulum-v1", 300, seed=1)
    for key in ("obs", "action", "state", "next_obs", "reward"):
        assert torch.equal(pendulum_ds.td[key], again.td[key])
    assert not torch.equal(pendulum_ds.state, other.state)
    r1 = collect("ccmbrl/PixelCartPole-v1", 100, sampler="rollout", seed=5)
    r2 = collect("ccmbrl/PixelCartPole-v1", 100, sampler="rollout", seed=5)
    assert torch.equal(r1.obs, r2.obs) and torch.equal(r1.action, r2.action)


def test_rollout_never_crosses_an_episode_boundary():
    ds = collect("ccmbrl/PixelCartPole-v1", 300, sampler="rollout", seed=0)
    assert ds.terminated.sum() >= 3  # random cart-pole episodes are short
    assert torch.equal(ds.next_obs[:, 0], ds.obs[:, 1])
    for i in range(len(ds) - 1):
        if ds.terminated[i]:  # the next row starts a fresh episode: padded history
            assert torch.equal(ds.obs[i + 1, 0], ds.obs[i + 1, 1])
        else:
            assert torch.equal(ds.state[i + 1], ds.next_state[i])
            assert torch.equal(ds.obs[i + 1], ds.next_obs[i])


def test_rollout_policies():
    ds = collect("ccmbrl/PixelCartPole-v1", 50, sampler="rollout", policy=lambda obs: 1, seed=0)
    assert bool((ds.action == 1).all())

    class Predictor:  # SB3's predict() interface
        def predict(self, obs, deterministic=False):
            return np.array([0.5], np.float32), None

    ds = collect("ccmbrl/PixelPendulum-v1", 20, sampler="rollout", policy=Predictor(), seed=0)
    assert torch.allclose(ds.action, torch.full((20, 1), 0.5))


def test_env_instance_and_env_kwargs():
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    ds = collect(env, 20, seed=0)
    assert ds.env_id == "ccmbrl/PixelPendulum-v1"
    ds2 = collect("ccmbrl/PixelPendulum-v1", 20, seed=0, env_kwargs={"dt": 0.1})
    assert torch.equal(ds.next_state, ds2.next_state)
    ds3 = collect("ccmbrl/PixelPendulum-v1", 20, seed=0)
    assert not torch.equal(ds.next_state, ds3.next_state)  # dt really changed the dynamics


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(n=0), ValueError, "n=0"),
        (dict(n=-5), ValueError, "n=-5"),
        (dict(n=10, sampler="grid"), ValueError, "sampler='grid'"),
        (dict(n=10, policy=lambda o: 0), ValueError, "policy"),
    ],
)
def test_bad_collect_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        collect("ccmbrl/PixelPendulum-v1", **kwargs)


def test_uniform_without_state_sampler_says_how_to_add_one():
    register_pixel_env(
        "test/PixelCartPoleV0-v0", "CartPole-v0", size=(32, 32), renderer="CartPole-v1"
    )
    with pytest.raises(ValueError, match="register_state_sampler"):
        collect("test/PixelCartPoleV0-v0", 10)
    with pytest.raises(TypeError, match="PixelObservation"):
        collect(gym.make("Pendulum-v1"), 10)


def test_slicing_indexing_and_from_tensors(pendulum_ds):
    part = pendulum_ds[10:20]
    assert isinstance(part, TransitionDataset) and len(part) == 10
    assert torch.equal(part.obs, pendulum_ds.obs[10:20])
    picked = pendulum_ds[torch.tensor([3, 1, 4])]
    assert torch.equal(picked.state, pendulum_ds.state[[3, 1, 4]])
    assert isinstance(pendulum_ds.td, TensorDict)
    obs = torch.zeros(5, 2, 8, 8, dtype=torch.uint8)
    ds = TransitionDataset.from_tensors(
        obs=obs, action=torch.zeros(5, 1), next_obs=obs.clone(),
        observation_space=gym.spaces.Box(0, 255, (2, 8, 8), np.uint8),
        action_space=gym.spaces.Box(-1, 1, (1,)),
    )  # fmt: skip
    assert ds.obs.data_ptr() == obs.data_ptr() and ds.state is None  # wrapped, not copied
    with pytest.raises(ValueError, match="first dimension"):
        TransitionDataset.from_tensors(
            obs=obs, action=torch.zeros(4, 1), next_obs=obs,
            observation_space=ds.observation_space, action_space=ds.action_space,
        )  # fmt: skip


def test_save_load_round_trip_memmap_and_overwrite(pendulum_ds, tmp_path):
    target = tmp_path / "pend"
    pendulum_ds.save(target)
    pendulum_ds[:50].save(target)  # replacing an existing dataset is allowed
    loaded = TransitionDataset.load(target)
    assert len(loaded) == 50 and isinstance(loaded.obs, MemoryMappedTensor)
    for key in pendulum_ds.td.keys():  # noqa: SIM118  (iterating a TensorDict walks rows)
        assert torch.equal(loaded.td[key], pendulum_ds.td[key][:50])
    assert loaded.observation_space == pendulum_ds.observation_space
    assert loaded.action_space == pendulum_ds.action_space
    assert loaded.env_id == "ccmbrl/PixelPendulum-v1" and loaded.meta["seed"] == 0
    header = json.loads((target / HEADER_NAME).read_text())
    assert header["ccmbrl_version"] == ccmbrl.__version__ and header["sampler"] == "uniform"
    assert header["arrays"]["obs"] == {"shape": [50, 2, 48, 48], "dtype": "uint8"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pend"]  # no temp dirs left


def test_load_rejects_truncated_foreign_and_damaged(pendulum_ds, tmp_path):
    target = pendulum_ds[:20].save(tmp_path / "d")
    data_dir = json.loads((target / HEADER_NAME).read_text())["data_dir"]
    with (target / data_dir / "obs.memmap").open("r+b") as f:
        f.truncate(100)
    with pytest.raises(ValueError, match="truncated"):
        TransitionDataset.load(target)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "data.bin").write_bytes(b"\0" * 10)
    with pytest.raises(ValueError, match="not a ccmbrl dataset"):
        TransitionDataset.load(foreign)
    with pytest.raises(ValueError, match="not a ccmbrl dataset"):
        pendulum_ds.save(foreign)  # refuses to replace something that is not a dataset
    bad = pendulum_ds[:5].save(tmp_path / "bad")
    (bad / HEADER_NAME).write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        TransitionDataset.load(bad)
    other = pendulum_ds[:5].save(tmp_path / "other")
    header = json.loads((other / HEADER_NAME).read_text())
    header["format"] = "something.else"
    (other / HEADER_NAME).write_text(json.dumps(header))
    with pytest.raises(ValueError, match="header"):
        TransitionDataset.load(other)


@pytest.mark.parametrize(
    "space",
    [
        gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
        gym.spaces.Box(np.array([-1.0, -2.0]), np.array([1.0, 2.0]), dtype=np.float64),
        gym.spaces.Box(0, 255, (2, 48, 48), np.uint8),
        gym.spaces.Discrete(3, start=-1),
        gym.spaces.MultiDiscrete([2, 3]),
        gym.spaces.MultiBinary(4),
        gym.spaces.Tuple([gym.spaces.Discrete(2), gym.spaces.Box(0, 1, (2,))]),
        gym.spaces.Dict({"a": gym.spaces.Discrete(2), "b": gym.spaces.Box(0, 1, (2,))}),
    ],
)
def test_space_json_round_trip(space):
    text = json.dumps(space_to_json(space), allow_nan=False)  # strict JSON
    assert space_from_json(json.loads(text)) == space
