"""One closed-loop evaluator: every controller through it, the oracle scored one way.

``ccmbrl evaluate --model oracle``, the sweep's oracle reference and the evaluator's own
``oracle_controller`` must give the same numbers on the same starts; before issue 10 the CLI
planned with unit weights, scored the cart-pole's actions with R = 0.01 instead of the preset's 1
and used the default CEM settings instead of the preset's.
"""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import ccmbrl  # noqa: F401
from ccmbrl import cli, sweep
from ccmbrl import evaluation as ev
from ccmbrl.agents import MPCPolicy
from ccmbrl.models import E2C
from ccmbrl.planning import RewardObjective, StateOracle, make_planner

N_STARTS, STEPS = 2, 6
MEANS = ("mpc_cost", "return", "time_in_goal")


def _cli_oracle(capsys, env_id: str) -> dict:
    argv = ["evaluate", "--env", env_id, "--model", "oracle", "--starts", str(N_STARTS),
            "--steps", str(STEPS), "-q"]  # fmt: skip
    assert cli.main(argv) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("env_id", ["ccmbrl/PixelPendulum-v1", "ccmbrl/PixelCartPole-v1"])
def test_cli_oracle_equals_sweep_oracle_equals_evaluator_oracle(capsys, tmp_path, env_id):
    preset = sweep.make_config(env_id)
    from_cli = _cli_oracle(capsys, env_id)
    cfg = sweep.make_config(env_id, n_starts=N_STARTS, eval_steps=STEPS)
    from_sweep = sweep.oracle_result(cfg, tmp_path, seed=0)

    env = gym.make(env_id, **preset.env_kwargs)
    protocol = ev.get_protocol(preset.eval_protocol)
    planner = make_planner(
        preset.planner, horizon=protocol.horizon, seed=0, **preset.planner_kwargs
    )
    controller = ev.oracle_controller(env, protocol, planner)
    from_evaluator = ev.evaluate_controller(
        controller, env, protocol, n_starts=N_STARTS, steps=STEPS, state_Q=preset.state_Q,
        state_R=preset.state_R, seed=0,
    )  # fmt: skip
    for key in MEANS:
        assert from_cli[key] == from_sweep[key] == from_evaluator[key], key
    assert from_cli["protocol"] == preset.eval_protocol and from_cli["planner"] == preset.planner

    # the old CLI path (unit latent weights, R = 0.01, default CEM) scores differently on the
    # cart-pole, whose preset charges its ±1 forces with R = 1
    if env_id == "ccmbrl/PixelCartPole-v1":
        oracle = StateOracle(env=env)
        old = ev.evaluate_control(
            oracle, env, make_planner("cem", horizon=protocol.horizon, seed=0), protocol,
            latent_fn=ev.oracle_latent_fn(oracle), n_starts=N_STARTS, steps=STEPS, seed=0,
        )  # fmt: skip
        assert old["mpc_cost"] < from_cli["mpc_cost"]
    env.close()


def test_a_state_oracle_given_to_evaluate_control_plans_on_its_own_cost():
    env = gym.make("ccmbrl/PixelCartPole-v1")
    planner = make_planner("random", horizon=3, seed=0, num_samples=16)
    kwargs = dict(n_starts=N_STARTS, steps=STEPS, seed=0)
    plain = ev.evaluate_control(StateOracle(env=env), env, planner, "cartpole", **kwargs)
    via = ev.evaluate_controller(ev.oracle_controller(env, "cartpole", planner), env, "cartpole",
                                 **kwargs)  # fmt: skip
    assert plain == via
    # the benchmark's path (true reward, explicit latent_fn) is the oracle controller's "return"
    oracle = StateOracle(env=env)
    bench = ev.evaluate_control(oracle, env, planner, "cartpole", latent_fn=ev.oracle_latent_fn(
        oracle), cost=RewardObjective(oracle), **kwargs)  # fmt: skip
    ret = ev.oracle_controller(env, "cartpole", planner, objective="return")
    assert bench == ev.evaluate_controller(ret, env, "cartpole", **kwargs)
    with pytest.raises(ValueError, match="objective='best' is unknown"):
        ev.oracle_controller(env, "cartpole", planner, objective="best")
    with pytest.raises(ValueError, match="is for Pendulum-v1"):
        ev.oracle_controller(env, "pendulum-balance")
    # outside a protocol (Gymnasium's episodes): the same controller on the true reward ...
    free = ev.oracle_controller(env, None, planner, objective="return")
    assert bench == ev.evaluate_controller(free, env, "cartpole", **kwargs)
    assert ev.oracle_controller(env, None, "random", objective="return").planner.horizon == 50
    # ... but no goal weights for the quadratic cost
    with pytest.raises(ValueError, match="protocol=None"):
        ev.oracle_controller(env, None, planner)
    env.close()


def test_mpc_policy_scores_as_the_latent_mpc_of_its_model():
    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    protocol = ev.get_protocol("pendulum-swingup")
    model = E2C.for_env(env).eval()
    goal_obs, _ = ccmbrl.envs.reset_to_state(env, np.zeros(2))
    policy = MPCPolicy(
        env.observation_space, env.action_space, world_model=model, planner="random", horizon=3,
        planner_kwargs={"num_samples": 16}, cost_Q=protocol.q, cost_R=protocol.r,
        goal_obs=goal_obs, seed=0, objective="quadratic",
    )  # fmt: skip
    kwargs = dict(n_starts=N_STARTS, steps=STEPS, seed=3)
    via_policy = ev.evaluate_controller(ev.PolicyController(policy), env, protocol, **kwargs)
    planner = make_planner("random", horizon=3, seed=0, num_samples=16)
    via_model = ev.evaluate_control(model, env, planner, protocol, **kwargs)
    assert via_policy == via_model
    with pytest.raises(TypeError, match="has no predict"):
        ev.PolicyController(model)
    env.close()


def test_zero_and_random_baselines():
    env = gym.make("ccmbrl/PixelPendulum-v1")
    zero = ev.evaluate_controller(ev.ZeroController(env.action_space), env, "pendulum-balance",
                                  n_starts=1, steps=10)  # fmt: skip
    # upright at rest is an equilibrium: no torque keeps it there at zero cost
    assert zero["time_in_goal"] == 1.0 and zero["mpc_cost"] == 0.0
    rand = ev.RandomController(env.action_space)
    ro = ev.run_episode(rand, env, np.array([0.0, 0.0]), 5, seed=1)
    again = ev.run_episode(rand, env, np.array([0.0, 0.0]), 5, seed=1)
    other = ev.run_episode(rand, env, np.array([0.0, 0.0]), 5, seed=2)
    np.testing.assert_array_equal(ro.actions, again.actions)
    assert not np.array_equal(ro.actions, other.actions)
    assert np.all(np.abs(ro.actions) <= env.action_space.high)
    env.close()
    space = gym.spaces.Discrete(2)  # CartPole's "nothing": alternate left and right
    assert [ev.zero_action(space, t) for t in range(4)] == [0, 1, 0, 1]
    assert isinstance(ev.ZeroController(space), ev.Controller)


class _Recorder:
    """A state controller that records the states it was given and acts with zero torque."""

    def __init__(self) -> None:
        self.seen, self.resets = [], []

    def reset(self, seed=None) -> None:
        self.resets.append(seed)

    def act(self, obs, info):
        self.seen.append(np.array(info["state"]))
        return np.zeros(1, dtype=np.float32)


def test_state_noise_controller_perturbs_only_the_state_it_is_told_to():
    env = gym.make("ccmbrl/PixelPendulum-v1")
    inner = _Recorder()
    noisy = ev.StateNoiseController(inner, [0.0, 0.5], seed=3)
    ro = ev.run_episode(noisy, env, np.array([0.2, 0.0]), 6, seed=4)
    seen = np.stack(inner.seen)
    np.testing.assert_array_equal(seen[:, 0], ro.states[:-1, 0])  # std 0: exact
    err = seen[:, 1] - ro.states[:-1, 1]
    assert np.all(err != 0) and 0.1 < err.std() < 2.0
    assert inner.resets[-1] == 4
    again = _Recorder()
    ev.run_episode(ev.StateNoiseController(again, [0.0, 0.5]), env, np.array([0.2, 0.0]), 6, seed=4)
    np.testing.assert_array_equal(np.stack(again.seen), seen)  # seeded by the episode
    for bad in ([0.0, -1.0], [[0.1]], [np.nan, 0.0]):
        with pytest.raises(ValueError, match="std="):
            ev.StateNoiseController(inner, bad)
    with pytest.raises(ValueError, match="one standard deviation per state variable"):
        ev.run_episode(ev.StateNoiseController(inner, [0.1]), env, np.array([0.2, 0.0]), 2)
    env.close()


def test_a_protocol_can_put_its_goal_on_a_position():
    p = ev.Protocol("car", "MountainCarContinuous-v0", (-0.6, 0.0), (-0.4, 0.0), 10, 0.05,
                    goal_index=0)  # fmt: skip
    assert p.in_goal(np.array([[0.45, 0.0], [0.3, 0.0]])).tolist() == [True, False]
    with pytest.raises(ValueError, match="goal_index=i"):
        ev.Protocol("x", "MountainCarContinuous-v0", (0.0, 0.0), (0.0, 0.0), 10, 0.1).in_goal(
            np.zeros((1, 2))
        )
