"""One record per env (issue 19): each fact written once, the old tables read-only views of the
records, the old registration functions front doors onto them, and one base-id function."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

import ccmbrl  # noqa: F401  (registers the built-in records)
from ccmbrl.envs import (
    BUILTIN_PIXEL_ENVS,
    ENV_RECORDS,
    RENDERERS,
    EnvRecord,
    PendulumRenderer,
    base_env_id,
    box_sampler,
    get_env_record,
    get_renderer,
    get_state_sampler,
    register_env,
    register_pixel_env,
    register_state_sampler,
)
from ccmbrl.envs.record import _RECORDS
from ccmbrl.evaluation.protocols import default_protocol, get_protocol
from ccmbrl.oracle import StateOracle
from ccmbrl.tasks import TASKS, Task, get_task, register_task

BUILTIN = ["Pendulum-v1", "CartPole-v1", "Acrobot-v1", "MountainCar-v0", "MountainCarContinuous-v0"]


@pytest.fixture
def registries():
    """Restore the records and Gymnasium's registry after a test that registers envs."""
    records, specs = dict(_RECORDS), dict(gym.registry)
    gym.register("test/Thing-v0", entry_point="gymnasium.envs.classic_control:PendulumEnv")
    yield
    _RECORDS.clear()
    _RECORDS.update(records)
    gym.registry.clear()
    gym.registry.update(specs)


@pytest.mark.parametrize("base_id", BUILTIN)
def test_each_builtin_record_is_what_every_old_table_shows(base_id):
    record = get_env_record(base_id)
    assert record.base_id == base_id
    assert BUILTIN_PIXEL_ENVS[record.pixel_id] == (base_id, record.image_size)
    assert RENDERERS[base_id] is record.renderer is get_renderer(base_id)
    assert get_state_sampler(base_id) is record.state_sampler
    assert TASKS[base_id] is record is get_task(record.pixel_id)
    env = gym.make(record.pixel_id)
    try:
        assert env.observation_space.shape == (record.frames, *record.image_size)
        assert base_env_id(env) == base_id and get_env_record(env) is record
    finally:
        env.close()


def test_the_builtin_configurations_describe_the_envs():
    kinds = {b: get_env_record(b).configuration for b in BUILTIN}
    assert kinds == {
        "Pendulum-v1": ("angle",),
        "CartPole-v1": ("linear", "angle"),
        "Acrobot-v1": ("angle", "angle"),
        "MountainCar-v0": ("linear",),
        "MountainCarContinuous-v0": ("linear",),
    }
    # model options are no fact of an env: the built-in records carry none
    assert all(not get_env_record(b).pixel_model_kwargs for b in BUILTIN)


def test_cartpole_limits_are_the_one_source_of_its_termination():
    record = get_env_record("CartPole-v1")
    states = np.random.default_rng(0).uniform(-3, 3, (500, 4))
    beyond = record.beyond_limits(states)
    assert beyond.any() and not beyond.all()
    x = torch.as_tensor(states)
    fallen = record.termination_fn(x, None, x)
    np.testing.assert_array_equal(fallen.numpy(), beyond)
    oracle = StateOracle("CartPole-v1")
    alive = oracle.continuation(x, None, x).numpy()
    np.testing.assert_array_equal(alive, (~beyond).astype(alive.dtype))
    # the env's own termination agrees (Gymnasium's thresholds)
    env = gym.make("CartPole-v1", disable_env_checker=True)  # states beyond its observation box
    env.reset(seed=0)
    for s in states[:50]:
        env.unwrapped.state = s.copy()
        env.unwrapped.steps_beyond_terminated = None
        next_state, _, terminated, _, _ = env.step(0)
        assert bool(record.beyond_limits(np.asarray(next_state)[None])[0]) == terminated
    env.close()
    # the state box (kept as it is written) lies inside the limits
    assert record.within_limits(record.state_sampler(np.random.default_rng(1), 1000)).all()


def test_a_record_without_limits_says_how_to_give_them():
    with pytest.raises(ValueError, match=r"'Acrobot-v1' has no termination limits.*limits="):
        get_env_record("Acrobot-v1").beyond_limits(np.zeros((1, 4)))


def test_the_views_are_read_only_and_name_the_registration():
    with pytest.raises(TypeError, match=r"RENDERERS is a read-only view.*register_env"):
        RENDERERS["Pendulum-v1"] = PendulumRenderer()
    with pytest.raises(TypeError, match=r"TASKS is a read-only view.*register_task"):
        del TASKS["Pendulum-v1"]
    with pytest.raises(KeyError):
        RENDERERS["NoSuchEnv-v0"]
    assert "ccmbrl/PixelPendulum-v1" in BUILTIN_PIXEL_ENVS and "Pendulum-v1" not in (
        BUILTIN_PIXEL_ENVS
    )


def test_register_env_is_one_call_for_every_fact(registries):
    draw = box_sampler([-1.0, -1.0], [1.0, 1.0])
    record = register_env(
        EnvRecord(
            "test/Thing-v0",
            goal_state=(0.0, 0.0),
            configuration=["angle"],
            pixel_id="test/PixelThing-v0",
            image_size=(16, 16),
            renderer=PendulumRenderer(),
            state_sampler=draw,
        )
    )
    assert record.configuration == ("angle",)  # normalised to a tuple
    env = gym.make("test/PixelThing-v0")
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 16, 16)
    np.testing.assert_array_equal(obs[-1], record.renderer(info["state"], (16, 16)))
    assert get_state_sampler("test/Thing-v0") is draw
    assert get_task("test/PixelThing-v0") is record
    assert register_env(record) is record  # a rerun cell: nothing changes


def test_the_old_front_doors_write_one_record(registries):
    draw = box_sampler([-1.0, -1.0], [1.0, 1.0])
    register_state_sampler("test/Thing-v0", draw)
    assert "test/Thing-v0" in ENV_RECORDS and "test/Thing-v0" not in TASKS  # no goal: no task
    with pytest.raises(ValueError, match="no task is registered for 'test/Thing-v0'"):
        get_task("test/Thing-v0")
    register_task(Task("test/Thing-v0", goal_state=(0.0, 0.0), configuration=("angle",)))
    register_task(Task("test/Thing-v0", goal_state=(1.0, 0.0), horizon=7))
    record = get_env_record("test/Thing-v0")
    # the task's fields replaced, the rest of the record kept
    assert record.goal_state == (1.0, 0.0) and record.horizon == 7
    assert record.state_sampler is draw and record.configuration == ("angle",)


def test_registration_errors_name_the_fix(registries):
    with pytest.raises(ValueError, match="no goal_state.*goal_state="):
        register_task(Task("test/Thing-v0"))
    with pytest.raises(TypeError, match="not a ccmbrl.tasks.Task"):
        register_task({"base_id": "test/Thing-v0"})
    with pytest.raises(TypeError, match="not a ccmbrl.envs.EnvRecord"):
        register_env("test/Thing-v0")
    with pytest.raises(ValueError, match=r"ccmbrl/ namespace.*'my/PixelThing-v0'"):
        register_env(EnvRecord("test/Thing-v0", pixel_id="ccmbrl/PixelThing-v0", image_size=(8, 8)))
    with pytest.raises(ValueError, match=r"needs the image size.*image_size=\(H, W\)"):
        register_env(EnvRecord("test/Thing-v0", pixel_id="test/PixelThing-v0"))
    with pytest.raises(ValueError, match=r"configuration=\('angular',\).*'angle', 'linear'"):
        EnvRecord("test/Thing-v0", configuration=("angular",))
    with pytest.raises(ValueError, match="one entry per configuration coordinate"):
        EnvRecord("test/Thing-v0", configuration="angle")
    with pytest.raises(TypeError, match="renderer=3 is not callable"):
        EnvRecord("test/Thing-v0", renderer=3)
    with pytest.raises(TypeError, match="non-empty Gymnasium id"):
        EnvRecord("")
    with pytest.raises(ValueError, match="has no goal state.*register_task"):
        EnvRecord("test/Thing-v0").goal()
    with pytest.raises(
        ValueError, match=r"no env record is registered for 'Nothing-v0'.*register_env"
    ):
        get_env_record("Nothing-v0")


def test_a_failed_pixel_registration_keeps_the_old_record(registries):
    first = register_env(
        EnvRecord("test/Thing-v0", pixel_id="test/PixelThing-v0", image_size=(8, 8))
    )
    other = EnvRecord("test/Thing-v0", pixel_id="test/PixelThing-v0", image_size=(16, 16))
    with pytest.raises(ValueError, match="registered already.*overwrite=True"):
        register_env(other)
    assert get_env_record("test/Thing-v0") is first
    register_env(other, overwrite=True)
    assert gym.make("test/PixelThing-v0", render_mode="rgb_array").observation_space.shape == (
        2,
        16,
        16,
    )


def test_pixel_model_kwargs_still_work_but_warn(registries):
    task = Task("test/Thing-v0", goal_state=(0.0, 0.0), pixel_model_kwargs={"position_dim": 2})
    with pytest.warns(DeprecationWarning, match=r"pixel_model_kwargs.*configuration="):
        register_task(task)
    assert get_task("test/Thing-v0").pixel_model_kwargs == {"position_dim": 2}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a record that describes its env warns of nothing
        register_task(Task("test/Thing-v0", goal_state=(0.0, 0.0), configuration=("angle",)))


def test_base_env_id_is_the_one_lookup_for_ids_envs_and_vector_envs(registries):
    assert base_env_id("ccmbrl/PixelPendulum-v1") == "Pendulum-v1"
    assert base_env_id("Unregistered-v0") == "Unregistered-v0"  # a dataset's id, kept as it is
    vec = DummyVecEnv([lambda: gym.make("ccmbrl/PixelCartPole-v1")])
    try:
        assert base_env_id(vec) == "CartPole-v1"
    finally:
        vec.close()
    plain = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    try:
        assert base_env_id(plain) == "Pendulum-v1"
    finally:
        plain.close()
    anonymous = gym.envs.classic_control.PendulumEnv()  # made without gym.make: no spec
    assert base_env_id(anonymous, default=None) is None
    with pytest.raises(ValueError, match="cannot tell the base env id.*gym.make"):
        base_env_id(anonymous)


def test_register_pixel_env_leaves_the_record_alone(registries):
    before = get_env_record("Pendulum-v1")
    register_pixel_env(
        "test/SmallPendulum-v1", "Pendulum-v1", size=(16, 16), renderer="Pendulum-v1"
    )
    assert get_env_record("Pendulum-v1") is before  # an env may have many pixel ids
    assert base_env_id("test/SmallPendulum-v1") == "Pendulum-v1"


def test_the_record_names_the_default_protocol():
    assert default_protocol("ccmbrl/PixelCartPole-v1") is get_protocol("cartpole")
    assert default_protocol("Pendulum-v1").base_id == "Pendulum-v1"
    with pytest.raises(ValueError, match=r"'Acrobot-v1' names no default protocol.*protocol="):
        default_protocol("Acrobot-v1")


def test_the_oracle_reads_its_facts_from_the_record():
    record = get_env_record("Pendulum-v1")
    oracle = StateOracle("Pendulum-v1")
    assert oracle.params == {"dt": record.default_dt, **record.physics}
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1, g=9.81)
    try:
        mine = StateOracle(env=env)
    finally:
        env.close()
    assert mine.dt == 0.1 and mine.params["g"] == 9.81  # the env's own constants
    with pytest.raises(ValueError, match=r"'MountainCar-v0' has no exact dynamics"):
        StateOracle(env=gym.make("ccmbrl/PixelMountainCar-v0"))
