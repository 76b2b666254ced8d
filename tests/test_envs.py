"""Tests of ccmbrl.envs: registration, PixelObservation, renderers, samplers, batched dynamics."""

from __future__ import annotations

import warnings

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ccmbrl  # noqa: F401  (registers the ids)
from ccmbrl.envs import (
    BUILTIN_PIXEL_ENVS,
    RENDERERS,
    PixelObservation,
    base_env_id,
    get_env_record,
    get_state_sampler,
    register_pixel_env,
    register_state_sampler,
    render_states,
    reset_to_state,
)
from ccmbrl.envs.dynamics import step_states

IDS = list(BUILTIN_PIXEL_ENVS)
BASES = [base for base, _ in BUILTIN_PIXEL_ENVS.values()]


def _gym_frame(env: gym.Env, state, size) -> np.ndarray:
    """Gymnasium's own picture of ``state``: render -> its gray weights -> area resize."""
    env.unwrapped.state = np.array(state, dtype=np.float64)
    if hasattr(env.unwrapped, "last_u"):
        env.unwrapped.last_u = None
    rgb = env.render()
    gray = np.sum(rgb * np.array([0.2125, 0.7154, 0.0721]), axis=-1).astype(np.uint8)
    return cv2.resize(gray, (size[1], size[0]), interpolation=cv2.INTER_AREA)


def _dark_centroid(img: np.ndarray) -> tuple[float, float]:
    """(row, col) centre of mass of the darkness of an image."""
    w = 255.0 - img.astype(np.float64)
    rows, cols = np.indices(img.shape)
    return float((w * rows).sum() / w.sum()), float((w * cols).sum() / w.sum())


@pytest.mark.parametrize("env_id", IDS)
def test_check_env_passes(env_id):
    env = gym.make(env_id)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_shapes_dtype_frame_order_and_state(env_id):
    base_id, size = BUILTIN_PIXEL_ENVS[env_id]
    env = gym.make(env_id)
    frames = get_env_record(base_id).frames
    assert env.observation_space == gym.spaces.Box(0, 255, (frames, *size), np.uint8)
    assert env.spec.max_episode_steps == gym.spec(base_id).max_episode_steps
    obs, info = env.reset(seed=3)
    assert obs.shape == (frames, *size) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[0], f) for f in obs)  # padded on reset by repetition
    assert info["state"].dtype == np.float64
    np.testing.assert_array_equal(obs[-1], RENDERERS[base_id](info["state"], size))
    for _ in range(3):
        prev = obs
        obs, _, term, trunc, info = env.step(env.action_space.sample())
        assert np.array_equal(obs[:-1], prev[1:])  # the stack moves one frame on
        np.testing.assert_array_equal(obs[-1], RENDERERS[base_id](info["state"], size))
        np.testing.assert_array_equal(info["state"], env.unwrapped.state)
        if term or trunc:
            break
    assert base_env_id(env) == base_id
    env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_same_dynamics_rewards_termination_as_base(env_id):
    base_id, _ = BUILTIN_PIXEL_ENVS[env_id]
    pix, base = gym.make(env_id), gym.make(base_id)
    _, info = pix.reset(seed=7)
    base.reset(seed=7)
    np.testing.assert_array_equal(info["state"], base.unwrapped.state)
    pix.action_space.seed(0)
    for _ in range(60):
        a = pix.action_space.sample()
        _, r1, te1, tr1, info = pix.step(a)
        _, r2, te2, tr2, _ = base.step(a)
        assert (r1, te1, tr1) == (r2, te2, tr2)
        np.testing.assert_array_equal(info["state"], base.unwrapped.state)
        if te1 or tr1:
            break


@pytest.mark.parametrize("base_id", BASES)
def test_geometry_matches_gymnasium_render(base_id):
    size = next(s for b, s in BUILTIN_PIXEL_ENVS.values() if b == base_id)
    env = gym.make(base_id, render_mode="rgb_array")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    states = get_state_sampler(base_id)(rng, 4)
    ours = render_states(base_id, states, size)
    for state, img in zip(states, ours):
        ref = _gym_frame(env, state, size)
        corr = np.corrcoef(ref.ravel().astype(float), img.ravel().astype(float))[0, 1]
        assert corr > 0.85, f"{base_id} state {state}: correlation {corr:.3f}"
    env.close()


def test_pendulum_upright_hanging_and_direction():
    r, size = RENDERERS["Pendulum-v1"], (48, 48)
    up, down = r(np.array([0.0, 0.0]), size), r(np.array([np.pi, 0.0]), size)
    left = r(np.array([np.pi / 2, 0.0]), size)  # positive θ turns counter-clockwise, as Gymnasium
    assert _dark_centroid(up)[0] < 23 < _dark_centroid(down)[0]
    assert _dark_centroid(left)[1] < 23
    assert abs(_dark_centroid(up)[1] - 23.5) < 1.5  # pivot in the centre column


def test_cart_left_right_and_pole_lean():
    r, size = RENDERERS["CartPole-v1"], (80, 80)
    left, right = r(np.array([-1.5, 0, 0, 0]), size), r(np.array([1.5, 0, 0, 0]), size)
    assert _dark_centroid(left)[1] < 40 < _dark_centroid(right)[1]
    lean = r(np.array([0, 0, 0.2, 0]), size).astype(int) - r(np.zeros(4), size).astype(int)
    top = lean[:45]  # positive θ leans the pole to the right, as Gymnasium draws it
    assert (top[:, 40:] < 0).sum() > (top[:, :40] < 0).sum()


def test_acrobot_and_mountain_car_geometry():
    down = RENDERERS["Acrobot-v1"](np.zeros(4), (64, 64))
    up = RENDERERS["Acrobot-v1"](np.array([np.pi, 0, 0, 0]), (64, 64))
    assert _dark_centroid(down)[0] > _dark_centroid(up)[0]
    car = RENDERERS["MountainCar-v0"]
    left = car(np.array([-1.0, 0]), (64, 64)).astype(int)
    right = car(np.array([0.4, 0]), (64, 64)).astype(int)
    only_left = np.nonzero(right - left > 50)  # pixels the car darkens only in the left picture
    only_right = np.nonzero(left - right > 50)
    assert only_left[1].mean() < 32 < only_right[1].mean()


@pytest.mark.parametrize("base_id", BASES)
def test_render_states_batch_equals_single(base_id):
    size = next(s for b, s in BUILTIN_PIXEL_ENVS.values() if b == base_id)
    states = get_state_sampler(base_id)(np.random.default_rng(1), 40)
    batch = render_states(base_id, states, size)
    assert batch.shape == (40, *size) and batch.dtype == np.uint8
    for s, img in zip(states, batch):
        np.testing.assert_array_equal(img, RENDERERS[base_id](s, size))
    assert len({img.tobytes() for img in batch}) > 30  # different states, different pictures


def test_kwargs_and_dt_pass_through():
    env = gym.make("ccmbrl/PixelPendulum-v1", g=9.8, dt=0.1, render_mode="rgb_array")
    env.reset(seed=0)
    assert env.unwrapped.g == 9.8 and env.unwrapped.dt == 0.1
    assert env.render().shape == (500, 500, 3)
    ref = gym.make("Pendulum-v1", g=9.8)
    ref.reset(seed=0)
    ref.unwrapped.dt = 0.1
    a = np.array([1.0], np.float32)
    _, r1, *_ = env.step(a)
    _, r2, *_ = ref.step(a)
    assert r1 == r2 and np.array_equal(env.unwrapped.state, ref.unwrapped.state)
    cart = gym.make("ccmbrl/PixelCartPole-v1", dt=0.01)
    assert cart.unwrapped.tau == 0.01
    with pytest.raises(ValueError, match="dt="):
        gym.make("ccmbrl/PixelMountainCar-v0", dt=0.1)


def test_gymnasium_chain_without_renderer():
    env = PixelObservation(gym.make("Pendulum-v1", render_mode="rgb_array"), size=(32, 40))
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 32, 40) and obs.dtype == np.uint8 and np.array_equal(obs[0], obs[1])
    nxt, *_, info2 = env.step(np.array([0.0], np.float32))
    assert np.array_equal(nxt[0], obs[1]) and "state" in info2
    obs, _ = reset_to_state(env, np.array([np.pi, 0.0]))
    assert _dark_centroid(obs[-1])[0] > 16  # hanging: below the pivot


def test_register_user_env_and_reset_to_state():
    register_pixel_env("test/PixelAcrobotOwnRender-v0", "Acrobot-v1", size=(40, 40), frames=3)
    env = gym.make("test/PixelAcrobotOwnRender-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3, 40, 40)
    pend = gym.make("ccmbrl/PixelPendulum-v1")
    target = np.array([0.5, 0.0])
    obs, info = reset_to_state(pend, target, seed=1)
    np.testing.assert_array_equal(info["state"], target)
    expected = RENDERERS["Pendulum-v1"](target, (48, 48))
    assert all(np.array_equal(f, expected) for f in obs)
    obs2, *_ = pend.step(np.array([0.0], np.float32))
    assert np.array_equal(obs2[0], expected) and not np.array_equal(obs2[1], expected)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(size=(0, 48)), "size"),
        (dict(size=(48, 48), frames=0), "frames"),
        (dict(size=(48, 48), renderer="NoSuchEnv-v0"), "renderer"),
    ],
)
def test_bad_wrapper_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PixelObservation(gym.make("Pendulum-v1", render_mode="rgb_array"), **kwargs)


def test_no_rgb_array_and_no_renderer_is_refused():
    with pytest.raises(ValueError, match="render_mode"):
        PixelObservation(gym.make("Pendulum-v1"), size=(48, 48))


def test_state_samplers():
    s = get_state_sampler("Pendulum-v1")(np.random.default_rng(0), 1000)
    assert s.shape == (1000, 2) and np.abs(s[:, 0]).max() <= np.pi and np.abs(s[:, 1]).max() <= 8
    with pytest.raises(ValueError, match="register_state_sampler"):
        get_state_sampler("NoSuchEnv-v0")
    register_state_sampler("test/Box-v0", lambda rng, n: np.zeros((n, 1)))
    assert get_state_sampler("test/Box-v0")(None, 3).shape == (3, 1)


@pytest.mark.parametrize("kwargs", [{}, {"g": 9.8}])
def test_batched_pendulum_step_is_bit_exact(kwargs):
    env = gym.make("Pendulum-v1", **kwargs).unwrapped
    env.reset(seed=0)
    env.dt = 0.1
    rng = np.random.default_rng(0)
    states = rng.uniform([-4, -9], [4, 9], size=(3000, 2))  # out-of-range speeds exercise clipping
    actions = rng.uniform(-2.5, 2.5, size=(3000, 1)).astype(np.float32)
    fast = step_states(env, states, actions)
    slow = step_states(env, states, actions, batched=False)
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)
