"""Tests of ccmbrl.experiment: the spec's JSON round trip and checks, and the runner's numbers
against the direct library calls it replaces."""

import copy
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from ccmbrl import experiment as xp
from ccmbrl.experiment import (
    ControllabilitySpec,
    DataSpec,
    EnvSpec,
    ExperimentSpec,
    ModelSpec,
    PlannerSpec,
    ProtocolSpec,
)

FAST_PLANNER = {"num_samples": 16, "num_elites": 4, "iterations": 1}


def tiny(model_name="FrameAE", **changes):
    """A seconds-long pendulum spec."""
    spec = ExperimentSpec(
        env=EnvSpec("ccmbrl/PixelPendulum-v1", {"dt": 0.1}),
        data=DataSpec(n=300),
        model=ModelSpec(model_name, epochs=1, dynamics_epochs=1),
        planner=PlannerSpec("icem", kwargs=FAST_PLANNER),
        protocol=ProtocolSpec("pendulum-swingup", n_starts=1, steps=4),
    )
    return spec.replace(**changes)


def test_spec_round_trips_through_json(tmp_path):
    spec = tiny(controllability=ControllabilitySpec(0.5, "log_min_eig"), seeds=[0, 3],
                data={"held_out": 100}, probe=True, name="x")  # fmt: skip
    again = ExperimentSpec.from_dict(json.loads(json.dumps(spec.to_dict())))
    assert again == spec and again.controllability.criterion == "log_min_eig"
    assert ExperimentSpec.load(spec.save(tmp_path / "s.json")) == spec
    assert ExperimentSpec.from_dict({}) == ExperimentSpec()  # every field has a default


def test_unknown_keys_are_refused_naming_the_key_and_the_known_ones():
    with pytest.raises(ValueError, match="unknown key 'modle' in spec") as err:
        ExperimentSpec.from_dict({"modle": {}}, "spec")
    assert "'model'" in str(err.value) and "did you mean 'model'" in str(err.value)
    with pytest.raises(ValueError, match="unknown key 'horizn' in spec.planner") as err:
        ExperimentSpec.from_dict({"planner": {"horizn": 3}}, "spec")
    assert "'horizon'" in str(err.value)


@pytest.mark.parametrize(
    "data, message",
    [
        ({"data": {"n": 0}}, "data.n=0 must be a whole number >= 1, e.g. 15000"),
        ({"data": {"sampler": "grid"}}, "data.sampler='grid' is unknown: choose one of"),
        ({"model": {"name": "FrameAe"}}, "did you mean 'FrameAE'"),
        ({"model": {"observation": "frames"}}, "model.observation='frames' is unknown"),
        ({"model": {"epochs": 2.5}}, "model.epochs=2.5 must be a whole number"),
        ({"model": {"lr": -1}}, "model.lr=-1 must be > 0"),
        ({"controllability": {"beta": -1}}, "controllability.beta=-1"),
        ({"controllability": {"criterion": "trace"}}, "controllability.criterion='trace'"),
        ({"planner": {"name": "pso"}}, "planner.name='pso' is unknown"),
        ({"planner": {"horizon": 0}}, "planner.horizon"),
        ({"planner": {"kwargs": {"horizon": 5}}}, "set planner.horizon instead"),
        ({"protocol": {"name": "swingup"}}, "protocol.name='swingup' is unknown"),
        ({"protocol": {"objective": "cost"}}, "protocol.objective='cost' is unknown"),
        ({"seeds": []}, "seeds=[] must be a non-empty list"),
        ({"probe": True}, "probe=True needs held-out data: set data.held_out"),
        ({"env": "Pendulum-v1"}, "env must be a JSON object of its fields"),
    ],
)  # fmt: skip
def test_bad_values_name_the_value_and_the_fix(data, message):
    with pytest.raises(ValueError) as err:
        ExperimentSpec.from_dict(data, "spec")
    assert message in str(err.value)


def test_bad_env_and_protocol_are_refused_when_run():
    with pytest.raises(ValueError, match="env.id='ccmbrl/PixelPendulm-v1' is not registered"):
        xp.make_env(tiny(env={"id": "ccmbrl/PixelPendulm-v1"}))
    spec = tiny(protocol={"name": "cartpole"})
    env = xp.make_env(spec)
    with pytest.raises(ValueError, match="is for CartPole-v1.*or null for the env's own"):
        xp.resolve_protocol(spec, env)
    env.close()
    with pytest.raises(ValueError, match="pass seed= to run a step"):
        tiny(seeds=[0, 1]).seed  # noqa: B018


def test_override_applies_section_field_settings():
    spec = tiny().override('model.kwargs={"blur": 0}', "model.epochs=3", "seeds=[2]",
                           "controllability.beta=0.5", "planner.name=cem")  # fmt: skip
    assert spec.model.kwargs == {"blur": 0} and spec.model.epochs == 3 and spec.seeds == [2]
    assert spec.controllability.beta == 0.5 and spec.planner.name == "cem"
    with pytest.raises(ValueError, match="unknown key 'epoch' in spec.model"):
        tiny().override("model.epoch=3")
    with pytest.raises(ValueError, match="is not SECTION.FIELD=VALUE"):
        tiny().override("model.epochs")


def test_spec_from_argv_and_variants():
    parser = xp.spec_parser(tiny())
    argv = ["model.epochs=2", "--variant", '{"planner.horizon": 7}', "--variant", "{}"]
    spec, args = xp.spec_from_argv(parser, argv)
    variants = xp.variants_from_args(args, spec)
    assert spec.model.epochs == 2 and [v.planner.horizon for v in variants] == [7, None]
    with pytest.raises(SystemExit):
        xp.spec_from_argv(tiny(), ["data.n=-3"])


def test_a_spec_without_a_protocol_is_scored_on_the_one_the_env_record_names():
    from ccmbrl.evaluation import default_protocol
    from ccmbrl.sweep import NAMED_PRESETS, PRESETS

    for env_id, name in [("ccmbrl/PixelPendulum-v1", "pendulum-swingup"),
                         ("ccmbrl/PixelCartPole-v1", "cartpole"),
                         ("ccmbrl/PixelAcrobot-v1", None)]:  # fmt: skip
        env = gym.make(env_id)
        protocol = xp.resolve_protocol(tiny(env={"id": env_id}, protocol={"name": None}), env)
        assert (None if protocol is None else protocol.name) == name  # None: Gymnasium's starts
        if name is not None:
            assert protocol is default_protocol(env)
        env.close()
    # the sweep presets ask the same record
    assert PRESETS["ccmbrl/PixelCartPole-v1"].eval_protocol == "cartpole"
    assert NAMED_PRESETS["frameae"].eval_protocol == default_protocol("Pendulum-v1").name


def test_runner_gives_the_numbers_of_the_direct_calls():
    from ccmbrl import evaluation as ev
    from ccmbrl.data import collect
    from ccmbrl.models import FrameAE
    from ccmbrl.planning import RewardObjective, make_planner, resolve_horizon
    from ccmbrl.recipes import train_model

    spec = tiny()
    row = xp.run(spec).rows[0]

    env = gym.make("ccmbrl/PixelPendulum-v1", dt=0.1)
    ds = collect(env, 300, seed=0)
    torch.manual_seed(0)
    model = FrameAE.for_env(env)
    train_model(model, ds, seed=0, epochs=1, dynamics_epochs=1)
    model.eval()
    planner = make_planner("icem", horizon=resolve_horizon(env), seed=0, **FAST_PLANNER)
    direct = ev.evaluate_control(model, env, planner, "pendulum-swingup",
                                 cost=RewardObjective(model), n_starts=1, steps=4)  # fmt: skip
    env.close()
    for key in ("return_per_start", "mpc_cost_per_start", "time_in_goal_per_start"):
        assert row[key] == direct[key], key
    assert row["horizon"] == 20 and row["protocol"] == "pendulum-swingup"


def test_state_model_and_refit_match_the_direct_calls():
    from ccmbrl import evaluation as ev
    from ccmbrl.losses import ControllabilityLoss
    from ccmbrl.models import MLP
    from ccmbrl.planning import RewardObjective, StateOracle, make_planner

    spec = tiny("MLP", model={"observation": "state"})
    env = xp.make_env(spec)
    ds = xp.make_dataset(spec, env)
    mlp = xp.build_model(spec, env)
    xp.train(spec, mlp, xp.model_dataset(spec, ds, env))
    mlp.eval()
    row = xp.score(spec, mlp, env)

    oracle = StateOracle(env=env)
    torch.manual_seed(0)
    direct_mlp = MLP((3,), 1)
    from ccmbrl.recipes import train_model

    train_model(direct_mlp, oracle.state_dataset(ds), seed=0, epochs=1)
    direct_mlp.eval()
    planner = make_planner("icem", horizon=20, seed=0, **FAST_PLANNER)
    direct = ev.evaluate_control(direct_mlp, env, planner, "pendulum-swingup",
                                 latent_fn=ev.oracle_latent_fn(oracle),
                                 cost=RewardObjective(direct_mlp), n_starts=1, steps=4)  # fmt: skip
    assert row["return_per_start"] == direct["return_per_start"]

    # β applied in a refit of FrameAE's latent dynamics, as ccmbrl.recipes.fit_dynamics does it
    from ccmbrl.recipes import fit_dynamics

    pixel_spec = tiny(controllability=ControllabilitySpec(1e-4))
    fae = xp.build_model(pixel_spec, env)
    xp.train(tiny(), fae, ds)
    by_hand = copy.deepcopy(fae)
    xp.refit_dynamics(pixel_spec, fae, ds)
    fit_dynamics(by_hand, ds, epochs=1, seed=0, plugins=[ControllabilityLoss(beta=1e-4)])
    z, a = torch.randn(5, fae.latent_dim), torch.zeros(5, fae.action_dim)
    with torch.no_grad():
        assert torch.equal(fae.transition(z, a), by_hand.transition(z, a))
    with pytest.raises(ValueError, match="no 'dynamics' stage to refit"):
        xp.refit_dynamics(spec, mlp, xp.model_dataset(spec, ds, env))
    env.close()


def test_episodes_protocol_and_random_rows():
    spec = ExperimentSpec(env=EnvSpec("ccmbrl/PixelAcrobot-v1"), model=ModelSpec("random"),
                          protocol=ProtocolSpec(n_starts=3, steps=6), seeds=[0, 1])  # fmt: skip
    result = xp.run(spec)
    assert [r["lengths"] for r in result.rows] == [[6, 6, 6]] * 2
    assert result.mean("return") == pytest.approx(np.mean([r["return"] for r in result.rows]))
    again = xp.run(spec)
    assert [r["return_per_start"] for r in again.rows] == [r["return_per_start"] for r in
                                                             result.rows]  # fmt: skip
    with pytest.raises(ValueError, match="no row has 'time_in_goal'"):
        result.mean("time_in_goal")
    quadratic = spec.replace(model={"name": "MLP", "observation": "features"},
                             protocol={"objective": "quadratic"})  # fmt: skip
    env = xp.make_env(quadratic)
    mlp = xp.build_model(quadratic, env, seed=0)
    assert mlp.obs_shape == (6,)  # Acrobot's two angles as cos/sin, two speeds
    with pytest.raises(ValueError, match="set protocol.objective to 'return'"):
        xp.make_controller(quadratic, mlp, env, seed=0)
    env.close()


def test_runner_fits_and_plans_with_the_spec_value():
    from ccmbrl import evaluation as ev
    from ccmbrl.planning import RewardObjective, fit_value, make_planner

    spec = tiny("MLP", model={"observation": "features"}, value={"steps": 30})
    row = xp.run(spec).rows[0]
    assert {"value_td_loss", "value_v_loss", "value_s"} <= set(row)
    env = xp.make_env(spec)
    ds = xp.make_dataset(spec, env)
    mlp = xp.build_model(spec, env)
    data = xp.model_dataset(spec, ds, env)
    xp.train(spec, mlp, data)
    mlp.eval()
    value, info = fit_value(mlp, data, steps=30, seed=0)
    assert info["td_loss"] == row["value_td_loss"]
    planner = make_planner("icem", horizon=20, seed=0, **FAST_PLANNER)
    direct = ev.evaluate_control(mlp, env, planner, "pendulum-swingup",
                                 latent_fn=xp.latent_fn(spec, env),
                                 cost=RewardObjective(mlp, terminal_value=value), n_starts=1,
                                 steps=4)  # fmt: skip
    assert row["return_per_start"] == direct["return_per_start"]
    env.close()


def test_feature_models_learn_what_the_task_knows_only_on_the_state_layout():
    # CartPole-v1's known termination reads θ at index 2 of the state; its features hold cos θ
    # there, so a features model must learn the reward and termination instead
    for observation, known in (("state", "CartPole-v1"), ("features", None)):
        spec = tiny("MLP", env={"id": "ccmbrl/PixelCartPole-v1", "kwargs": {}},
                    model={"observation": observation}, protocol={"name": "cartpole"})  # fmt: skip
        env = xp.make_env(spec)
        assert xp.build_model(spec, env).known_reward == known
        env.close()
    # where the features are the state (MountainCarContinuous: no angle), the known reward stays
    spec = tiny("MLP", env={"id": "ccmbrl/PixelMountainCarContinuous-v0", "kwargs": {}},
                model={"observation": "features"}, protocol={"name": None})  # fmt: skip
    env = xp.make_env(spec)
    assert xp.build_model(spec, env).known_reward == "MountainCarContinuous-v0"
    env.close()
