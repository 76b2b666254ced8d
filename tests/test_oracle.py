"""StateOracle: the true Pendulum / CartPole dynamics in torch, as a WorldModel."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ccmbrl.planning
from ccmbrl.models.base import WorldModel, to_model_action
from ccmbrl.oracle import StateOracle


def test_reexported_from_planning():
    assert ccmbrl.planning.StateOracle is StateOracle
    assert issubclass(StateOracle, WorldModel)


@pytest.mark.parametrize("dt", [0.05, 0.1])
def test_pendulum_transition_matches_gymnasium(dt):
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.dt = dt
    oracle = StateOracle(env=env)
    assert oracle.dt == dt and oracle.latent_dim == 3 and oracle.action_dim == 1
    rng = np.random.default_rng(0)
    # High speeds and full torques exercise Gymnasium's clipping of θ̇.
    states = np.c_[rng.uniform(-np.pi, np.pi, 40), rng.uniform(-8, 8, 40)]
    states[:5, 1] = 8.0
    actions = rng.uniform(-2, 2, (40, 1)).astype(np.float32)
    actions[:5] = 2.0
    z = oracle.state_to_latent(torch.as_tensor(states))
    a = to_model_action(env.action_space, actions).double()
    nxt = oracle.transition(z, a)
    for i in range(40):
        env.unwrapped.state = states[i].copy()
        env.step(actions[i])
        th, thdot = env.unwrapped.state
        expected = np.array([np.cos(th), np.sin(th), thdot])
        np.testing.assert_allclose(nxt[i].numpy(), expected, atol=1e-6)


@pytest.mark.parametrize("integrator", ["euler", "semi-implicit"])
def test_cartpole_transition_matches_gymnasium(integrator):
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    env.unwrapped.kinematics_integrator = integrator
    oracle = StateOracle(env=env)
    assert oracle.latent_dim == 4 and oracle.action_dim == 2 and oracle.dt == 0.02
    rng = np.random.default_rng(1)
    states = rng.uniform(-0.2, 0.2, (20, 4))
    actions = rng.integers(0, 2, 20)
    nxt = oracle.transition(
        oracle.state_to_latent(torch.as_tensor(states)),
        to_model_action(env.action_space, actions).double(),
    )
    for i in range(20):
        env.unwrapped.state = states[i].copy()
        env.step(int(actions[i]))
        np.testing.assert_allclose(nxt[i].numpy(), env.unwrapped.state, atol=1e-10)


def test_base_id_and_dt_without_env():
    p = StateOracle("Pendulum-v1", dt=0.1)
    assert p.dt == 0.1 and p.obs_shape == (2, 48, 48)
    assert isinstance(p.action_space, gym.spaces.Box)
    c = StateOracle("CartPole-v1")
    assert c.obs_shape == (2, 80, 80) and isinstance(c.action_space, gym.spaces.Discrete)
    assert c.config() == {"base_id": "CartPole-v1", "dt": 0.02, "obs_shape": [2, 80, 80]}


@pytest.mark.parametrize("base_id", ["Pendulum-v1", "CartPole-v1"])
def test_linearize_matches_finite_differences(base_id):
    oracle = StateOracle(base_id)
    torch.manual_seed(0)
    state = torch.rand(5, oracle.state_dim, dtype=torch.float64) * 0.4 - 0.2
    z = oracle.state_to_latent(state)
    a = torch.rand(5, oracle.action_dim, dtype=torch.float64) * 1.6 - 0.8
    A, B = oracle.linearize(z, a)
    assert A.shape == (5, oracle.latent_dim, oracle.latent_dim)
    assert B.shape == (5, oracle.latent_dim, oracle.action_dim)
    eps = 1e-6
    for j in range(oracle.action_dim):
        da = torch.zeros_like(a)
        da[:, j] = eps
        fd = (oracle.transition(z, a + da) - oracle.transition(z, a - da)) / (2 * eps)
        torch.testing.assert_close(B[..., j], fd, atol=1e-6, rtol=1e-5)
    assert torch.isfinite(A).all()


def test_encode_takes_states_and_refuses_images():
    oracle = StateOracle("Pendulum-v1")
    post = oracle.encode(np.array([[0.0, 1.0]]))
    torch.testing.assert_close(post.mean, torch.tensor([[1.0, 0.0, 1.0]]))
    with pytest.raises(ValueError, match="state_to_latent"):
        oracle.encode(torch.zeros(1, 2, 48, 48, dtype=torch.uint8))
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        oracle.state_to_latent(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        oracle.state_to_latent(np.array([np.nan, 0.0]))
    with pytest.raises(TypeError, match="no decoder"):
        oracle.decode(torch.zeros(1, 3))
    with pytest.raises(TypeError, match="nothing to fit"):
        oracle.loss({})


def test_latent_state_roundtrip():
    oracle = StateOracle("Pendulum-v1")
    s = torch.tensor([[0.3, -2.0], [-3.0, 5.0]], dtype=torch.float64)
    torch.testing.assert_close(oracle.latent_to_state(oracle.state_to_latent(s)), s)


def test_a_pixel_id_gives_the_oracle_of_its_base_env():
    # the base id is asked of ccmbrl.envs.base_env_id, not parsed from the id
    oracle = StateOracle("ccmbrl/PixelCartPole-v1")
    assert oracle.base_id == "CartPole-v1" and oracle.family == "CartPole"
    assert oracle.obs_shape == (2, 80, 80)


def test_bad_construction():
    with pytest.raises(ValueError, match="'Acrobot-v1' has no exact dynamics.*CartPole-v1"):
        StateOracle("Acrobot-v1")
    with pytest.raises(TypeError, match="not a string"):
        StateOracle(3)
    with pytest.raises(ValueError, match="dt"):
        StateOracle("Pendulum-v1", dt=-0.1)
    with pytest.raises(ValueError, match="MountainCar"):
        StateOracle(env=gym.make("MountainCarContinuous-v0"))
