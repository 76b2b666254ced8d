"""Tests of ccmbrl.evaluation: the closed-loop runner, costs, protocols, controllability, strips."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import ccmbrl  # noqa: F401
from ccmbrl import evaluation as ev
from ccmbrl.data import collect
from ccmbrl.models import E2C
from ccmbrl.planning import StateOracle, make_planner
from ccmbrl.tasks import get_task

ENV_IDS = ["ccmbrl/PixelPendulum-v1", "ccmbrl/PixelCartPole-v1"]
PROTOCOL_FOR = {
    "ccmbrl/PixelPendulum-v1": "pendulum-swingup",
    "ccmbrl/PixelCartPole-v1": "cartpole",
}


@pytest.fixture(scope="module")
def pendulum():
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    yield env
    env.close()


def test_wrap_angle():
    x = np.array([0.0, math.pi, -math.pi, 3 * math.pi / 2, 7.0])
    w = ev.wrap_angle(x)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.cos(w), np.cos(x)) and np.allclose(np.sin(w), np.sin(x))


@pytest.mark.parametrize("name", sorted(ev.PROTOCOLS))
def test_protocol_start_states_seeded_and_in_range(name):
    p = ev.PROTOCOLS[name]
    a, b = p.start_states(seed=3), p.start_states(seed=3)
    assert a.shape == (p.n_starts, len(p.start_low))
    np.testing.assert_array_equal(a, b)
    idx = get_task(p.base_id).goal_angle_index
    lo, hi = p.start_low[idx], p.start_high[idx]
    theta = np.abs(a[:, idx]) if p.mirror else a[:, idx]
    assert np.all(theta >= lo - 1e-12) and np.all(theta <= hi + 1e-12)
    if p.base_id == "CartPole-v1":  # inside CartPole-v1's 12° termination bound
        assert np.all(np.abs(a[:, idx]) < math.radians(12))


def test_upright_starts_are_nudged_but_within_the_motors_reach():
    import gymnasium as gym

    p = ev.PROTOCOLS["pendulum-upright"]
    starts = p.start_states(seed=0, n=200)
    pend = gym.make("Pendulum-v1").unwrapped
    g, m, length, u = pend.g, pend.m, pend.l, pend.max_torque
    # Pendulum-v1: θ̈ = 3g/(2l)·sin θ + 3/(m l²)·u; the motor must beat gravity at the start
    assert np.all(3 * g / (2 * length) * np.sin(np.abs(starts[:, 0])) < 3 / (m * length**2) * u)
    assert (
        np.all(np.abs(starts[:, 0]) >= 0.1)
        and np.any(starts[:, 0] < 0)
        and np.any(starts[:, 0] > 0)
    )
    assert np.all(p.in_goal(starts)) and len(np.unique(starts, axis=0)) == len(starts)


def test_protocol_presets_match_reference():
    hang = ev.PROTOCOLS["pendulum-hanging"]
    assert hang.start_low[0] == pytest.approx(math.pi - 0.5)
    assert hang.start_high[0] == pytest.approx(math.pi + 0.5)
    up = ev.PROTOCOLS["pendulum-swingup"]
    assert (up.steps, up.horizon, up.goal_radius) == (100, 10, pytest.approx(math.pi / 6))
    cp = ev.PROTOCOLS["cartpole"]
    assert (cp.steps, cp.horizon, cp.q) == (50, 5, 100.0)
    assert up.in_goal(np.array([[0.1, 0.0], [2 * math.pi + 0.1, 0.0], [1.0, 0.0]])).tolist() == [
        True,
        True,
        False,
    ]
    with pytest.raises(ValueError, match="unknown protocol"):
        ev.get_protocol("nope")


def test_quadratic_state_cost_wraps_angles():
    goal = np.zeros(2)
    states = np.array([[2 * math.pi, 0.0], [0.0, 2.0]])
    actions = np.array([[1.0], [2.0]])
    c = ev.quadratic_state_cost(states, actions, goal, Q=1.0, R=0.01, angle_indices=(0,))
    assert c == pytest.approx(0.0 + 4.0 + 0.01 * (1 + 4))
    c2 = ev.quadratic_state_cost(states, actions, goal, Q=1.0, R=0.01)
    assert c2 > c  # without wrapping 2π costs (2π)²


def test_action_vector_discrete_is_plus_minus_one():
    space = gym.spaces.Discrete(2)
    assert ev.action_vector(space, 0).tolist() == [-1.0]
    assert ev.action_vector(space, 1).tolist() == [1.0]
    box = gym.spaces.Box(-2, 2, (1,))
    assert ev.action_vector(box, np.array([1.5])).tolist() == [1.5]


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_run_mpc_oracle_closed_loop(env_id):
    env = gym.make(env_id)
    oracle = StateOracle(env=env)
    protocol = ev.get_protocol(PROTOCOL_FOR[env_id])
    start = protocol.start_states(0, 1)[0]
    planner = make_planner("random", horizon=3, seed=0, num_samples=32)
    cost = ev.oracle_cost(oracle, env, protocol)
    ro = ev.run_mpc(
        oracle, env, planner, cost, start, 6, latent_fn=ev.oracle_latent_fn(oracle), seed=0
    )
    assert ro.states.shape[0] == len(ro.actions) + 1 and 1 <= len(ro.actions) <= 6
    np.testing.assert_allclose(ro.states[0], start)  # reset_to_state put the env there
    assert np.isfinite(ro.ret)
    # same seeds → same trajectory
    ro2 = ev.run_mpc(
        oracle, env, planner, cost, start, 6, latent_fn=ev.oracle_latent_fn(oracle), seed=0
    )
    np.testing.assert_array_equal(ro.states, ro2.states)
    env.close()


def test_oracle_balances_pendulum(pendulum):
    """The true-state oracle through the same runner holds the pendulum upright."""
    oracle = StateOracle(env=pendulum)
    planner = make_planner("cem", horizon=5, seed=0, num_samples=64, iterations=2)
    res = ev.evaluate_control(
        oracle,
        pendulum,
        planner,
        "pendulum-balance",
        latent_fn=ev.oracle_latent_fn(oracle),
        cost=ev.oracle_cost(oracle, pendulum, "pendulum-balance"),
        n_starts=1,
        steps=15,
    )
    assert res["time_in_goal"] == 1.0
    assert res["mpc_cost"] < 1.0
    assert len(res["mpc_cost_per_start"]) == 1


def test_evaluate_control_rejects_wrong_protocol(pendulum):
    oracle = StateOracle(env=pendulum)
    with pytest.raises(ValueError, match="protocol 'cartpole' is for CartPole-v1"):
        ev.evaluate_control(oracle, pendulum, make_planner("random"), "cartpole")


def test_learned_model_metrics(pendulum):
    torch.manual_seed(0)
    model = E2C.for_env(pendulum).eval()
    ds = collect(pendulum, 128, seed=0)
    ctrl = ev.model_controllability(model, ds, max_samples=64)
    assert set(ctrl) == {"log_det_W", "log_min_eig_W"}
    assert all(math.isfinite(v) for v in ctrl.values())
    assert ctrl["log_min_eig_W"] <= ctrl["log_det_W"] / 2 + 1e-6  # λmin² ≤ det W for n = 2
    probe = ev.fit_linear_probe(model, ds)
    assert probe.weight.shape == (model.latent_dim + 1, 3)  # (cos θ, sin θ, θ̇)
    pred = ev.prediction_error(model, pendulum, k_max=4, n_trajectories=3, probe=probe, seed=0)
    assert [f"pred_error_{k}" for k in range(1, 5)] == [k for k in pred if "state" not in k]
    assert all(0 < pred[f"pred_error_{k}"] < 5 for k in range(1, 5))
    assert all(pred[f"pred_state_error_{k}"] >= 0 for k in range(1, 5))
    res = ev.evaluate_control(
        model, pendulum, make_planner("random", horizon=3, num_samples=16, seed=0),
        "pendulum-hanging", n_starts=2, steps=4,
    )  # fmt: skip
    assert len(res["return_per_start"]) == 2 and 0 <= res["time_in_goal"] <= 1


def test_linear_probe_recovers_linear_latents():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(50, 3))
    w = rng.normal(size=(4, 2))
    probe = ev.LinearProbe(w)
    np.testing.assert_allclose(probe.predict(z), z @ w[:3] + w[3])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_prediction_strip_png(tmp_path, env_id):
    env = gym.make(env_id)
    torch.manual_seed(0)
    m = E2C.for_env(env).eval()
    path = ev.prediction_strip(env, {"β = 0.5": m, "β = 0": m}, tmp_path / "strip.png")
    import matplotlib.image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > img.shape[1]  # 5 rows × 3 columns: taller than wide
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind
    env.close()


def test_strip_starts_follow_paper():
    # π/4 from the bottom in Gymnasium's convention (θ = 0 is up); cart-pole π/10 from the top
    assert get_task("Pendulum-v1").strip_start == pytest.approx((math.pi - math.pi / 4, 0.0))
    assert get_task("CartPole-v1").strip_start[2] == pytest.approx(math.pi / 10)


def test_prediction_error_survives_a_diverging_model(pendulum):
    torch.manual_seed(0)
    model = E2C.for_env(pendulum).eval()
    model.transition = lambda z, a: z * float("inf")  # open loop blows up to inf/NaN
    res = ev.prediction_error(model, pendulum, k_max=2, n_trajectories=2, seed=0)
    assert res["pred_error_2"] == pytest.approx(math.log(2), rel=1e-3)  # NaN → uninformative 0.5


def test_episode_returns_runs_gymnasiums_own_starts_and_refuses_no_episodes():
    from ccmbrl.evaluation import episode_returns

    class Push:  # always the same action: deterministic returns per start seed
        def reset(self, seed=None):
            self.seeds = [*getattr(self, "seeds", []), seed]

        def act(self, obs, info):
            return 1

    env, push = gym.make("CartPole-v1"), Push()
    out = episode_returns(push, env, 3, seed=7)
    assert push.seeds == [7, 8, 9] and len(out["return_per_start"]) == 3
    assert out["return"] == pytest.approx(np.mean(out["return_per_start"]))
    assert out["lengths"] == [int(r) for r in out["return_per_start"]]  # CartPole: 1 per step
    assert episode_returns(push, env, 1, seed=7, max_steps=2)["lengths"] == [2]
    with pytest.raises(ValueError, match="n_episodes=0"):
        episode_returns(push, env, 0, seed=0)


class _LinearModel(torch.nn.Module):
    """z' = 0.9 z + a, reward −z'²: the exact model of the data built below (plus ``bias``)."""

    latent_dim, action_dim, obs_shape, has_reward, is_recurrent = 1, 1, (1,), True, False

    def __init__(self, bias=0.0):
        super().__init__()
        self.bias = bias

    def encode(self, obs):
        return torch.distributions.Normal(obs.float(), 1.0)

    def transition(self, z, a):
        return 0.9 * z + a + self.bias

    def reward(self, z, a, z_next):
        return -(z_next[..., 0] ** 2)


def _linear_episodes(lengths, seed=0):
    from ccmbrl.data import TransitionDataset

    rng = np.random.default_rng(seed)
    obs, nxt, act = [], [], []
    for n in lengths:  # each episode starts anew, so its first obs is not the last one's next
        z = rng.normal(size=1)
        for _ in range(n):
            a = rng.uniform(-1, 1, size=1)
            obs.append(z), act.append(a)
            z = 0.9 * z + a
            nxt.append(z)
    obs, nxt, act = (
        torch.tensor(np.array(x).reshape(-1, 1), dtype=torch.float32) for x in (obs, nxt, act)
    )
    box = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    return TransitionDataset.from_tensors(
        obs=obs,
        next_obs=nxt,
        action=act,
        reward=-(nxt[:, 0] ** 2),
        observation_space=box,
        action_space=gym.spaces.Box(-1, 1, (1,), np.float32),
    )


def test_open_loop_errors_replay_whole_segments_and_are_zero_for_the_exact_model():
    data = _linear_episodes([10, 6])
    exact = ev.open_loop_errors(_LinearModel(), data, horizon=4)
    assert exact["segments"] == (10 - 4 + 1) + (6 - 4 + 1)  # no segment crosses an episode start
    assert exact["latent"] == pytest.approx(0, abs=1e-8)
    assert exact["return_mae"] == pytest.approx(0, abs=1e-4)
    off = ev.open_loop_errors(_LinearModel(bias=0.1), data, horizon=4)
    assert off["latent"] > 0.01 and off["return_mae"] > 0.01
    assert ev.open_loop_errors(_LinearModel(), data, horizon=11)["segments"] == 0
    assert ev.open_loop_errors(_LinearModel(), data, horizon=1)["segments"] == 16
    with pytest.raises(ValueError, match="horizon=0"):
        ev.open_loop_errors(_LinearModel(), data, horizon=0)
    with pytest.raises(ValueError, match="dataset is empty"):
        ev.open_loop_errors(_LinearModel(), _linear_episodes([]), horizon=1)
