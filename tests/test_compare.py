"""ccmbrl.compare: MPC vs SB3 agents on one env and budget, one TensorBoard root, one table."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from stable_baselines3.common.env_util import make_vec_env

from ccmbrl.agents import MPCAgent
from ccmbrl.compare import (
    ALGOS,
    ComparisonResult,
    _EvalCurve,  # the curve's callback (its effect on training)
    compare,
    default_algos,
    plot_eval_curves,
    plot_runs,
    read_curves,
    summarise_seeds,
)

PENDULUM = "ccmbrl/PixelPendulum-v1"
TINY_MPC = dict(
    horizon=3,
    planner_kwargs=dict(num_samples=16, num_elites=4, iterations=1),
    n_epochs=1,
    batch_size=16,
)


def test_compare_pendulum_tiny(tmp_path) -> None:
    root = tmp_path / "runs"
    result = compare(
        PENDULUM,
        48,
        algos=("MPC", "PPO", "SAC", "SAC-state"),
        tensorboard_log=str(root),
        n_eval_episodes=2,
        mpc_kwargs=TINY_MPC,
        sb3_kwargs={"SAC": dict(learning_starts=40, batch_size=8)},
        env_kwargs=dict(max_episode_steps=16),
        device="cpu",
        print_table=False,
    )
    assert isinstance(result, ComparisonResult)
    assert [r["algo"] for r in result.rows] == ["MPC", "PPO", "SAC", "SAC-state"]
    assert [r["observations"] for r in result.rows] == ["pixels"] * 3 + ["state"]
    for row in result.rows:
        assert np.isfinite(row["mean_return"]) and row["std_return"] >= 0.0
        assert -16 * 16.3 <= row["mean_return"] <= 0.0  # pendulum rewards are in [-16.3, 0]
        assert os.path.isdir(row["run_dir"])
    assert sorted(os.listdir(root)) == ["MPC_1", "PPO_1", "SAC-state_1", "SAC_1"]
    table = result.to_markdown()
    assert "| MPC | pixels |" in table and "±" in table

    result.save(tmp_path / "table.json")
    saved = json.loads((tmp_path / "table.json").read_text())
    assert saved["rows"][0]["algo"] == "MPC" and saved["total_timesteps"] == 48

    drawn = plot_runs(root, tmp_path / "curves.png")
    assert set(drawn) == {"MPC_1", "PPO_1", "SAC_1", "SAC-state_1"}
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_compare_state_env_tiny(tmp_path) -> None:
    """A plain state env: MPC learns an MLP model, SB3 agents use MlpPolicy, per-agent budgets."""
    root = tmp_path / "runs"
    result = compare(
        "Pendulum-v1",
        48,
        algos=("MPC", "PPO", "SAC"),
        algo_timesteps={"MPC": 32},
        tensorboard_log=str(root),
        n_eval_episodes=2,
        mpc_kwargs=TINY_MPC,
        sb3_kwargs={"SAC": dict(learning_starts=40, batch_size=8)},
        env_kwargs=dict(max_episode_steps=16),
        device="cpu",
        print_table=False,
    )
    assert [r["algo"] for r in result.rows] == ["MPC", "PPO", "SAC"]
    assert [r["observations"] for r in result.rows] == ["state"] * 3
    assert [r["timesteps"] for r in result.rows] == [32, 48, 48]
    mpc = result.rows[0]
    for row in result.rows:
        assert -16 * 16.3 <= row["mean_return"] <= 0.0
        assert row["train_seconds"] > 0.0 and row["eval_seconds"] > 0.0
    assert sorted(os.listdir(root)) == ["MPC_1", "PPO_1", "SAC_1"]
    assert mpc["run_dir"].rstrip("/").endswith("MPC_1")
    table = result.to_markdown()
    assert "| MPC | state | 32 |" in table and "| SAC | state | 48 |" in table
    assert set(plot_runs(root, tmp_path / "curves.png")) == {"MPC_1", "PPO_1", "SAC_1"}


def test_compare_eval_curve_same_starts_and_training_seconds(tmp_path) -> None:
    """``eval_freq``: evaluations during training from the final evaluation's starts; the last one
    is the final evaluation, and the rows' training seconds leave the evaluations out."""
    result = compare(
        "Pendulum-v1",
        48,
        algos=("MPC", "SAC"),
        algo_timesteps={"MPC": 32},
        tensorboard_log=str(tmp_path / "runs"),
        n_eval_episodes=2,
        eval_freq=16,
        mpc_kwargs=TINY_MPC,
        # no gradient step before 1,000 steps: SAC's deterministic policy stays its initial one
        sb3_kwargs={"SAC": dict(learning_starts=1000)},
        env_kwargs=dict(max_episode_steps=16),
        device="cpu",
        print_table=False,
    )
    mpc, sac = result.rows
    assert [p["timesteps"] for p in mpc["curve"]] == [16, 32]
    assert [p["timesteps"] for p in sac["curve"]] == [16, 32, 48]
    # a fixed policy from reseeded starts returns the same episodes at every point
    assert sac["curve"][0]["returns"] == sac["curve"][1]["returns"] == sac["curve"][2]["returns"]
    for row in (mpc, sac):
        curve = row["curve"]
        assert row["returns"] == curve[-1]["returns"]  # the last point is the final evaluation
        assert row["mean_return"] == pytest.approx(np.mean(curve[-1]["returns"]))
        seconds = [p["train_seconds"] for p in curve]
        assert seconds == sorted(seconds) and 0.0 <= seconds[0] <= row["train_seconds"]
        assert all(p["eval_seconds"] > 0.0 for p in curve)
    curves = read_curves(tmp_path / "runs", tag="eval/mean_reward")
    np.testing.assert_array_equal(curves["SAC_1"]["steps"], [16, 32, 48])
    np.testing.assert_allclose(curves["SAC_1"]["values"], [p["mean_return"] for p in sac["curve"]])
    with pytest.raises(ValueError, match="eval_freq=0 must be an integer >= 1"):
        compare("Pendulum-v1", 10, algos=("PPO",), eval_freq=0, tensorboard_log=None)


def test_evaluations_leave_training_and_the_final_policy_as_they_were() -> None:
    """A run with ``eval_freq`` trains what the same seed's run without one trains, and its final
    row evaluates the final policy (SB3's SAC takes its last gradient step after the last step's
    callback; an MPC agent's planner would restart at the evaluation's episode starts)."""
    mpc_kwargs = {**TINY_MPC, "learning_starts": 8, "train_freq": 8}
    runs = [
        compare(
            "Pendulum-v1",
            40,
            algos=("MPC", "SAC"),
            tensorboard_log=None,
            n_eval_episodes=1,
            eval_freq=freq,
            mpc_kwargs=mpc_kwargs,
            sb3_kwargs={"SAC": dict(learning_starts=8, batch_size=8)},
            env_kwargs=dict(max_episode_steps=16),
            device="cpu",
            print_table=False,
        )
        for freq in (None, 20)
    ]
    for plain, curved in zip(*(r.rows for r in runs)):
        assert plain["returns"] == curved["returns"], plain["algo"]
        assert [p["timesteps"] for p in curved["curve"]] == [20, 40]

    # the planner's state: the actions taken after an evaluation in mid-episode (step 20 of
    # 16-step episodes) are the actions taken without it
    actions = []
    for freq in (None, 20):
        env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, env_kwargs=dict(max_episode_steps=16))
        agent = MPCAgent("auto", env, seed=0, **mpc_kwargs)
        eval_env = make_vec_env("Pendulum-v1", n_envs=1, env_kwargs=dict(max_episode_steps=16))
        curve = None if freq is None else _EvalCurve(eval_env, 10_000, freq, 1, until=40)
        agent.learn(40, callback=curve)
        actions.append(np.asarray(agent.buffer_dataset().td["action"]))
    np.testing.assert_array_equal(actions[0], actions[1])


def _seed_result(seed: int, env_id: str = "Pendulum-v1") -> ComparisonResult:
    """A stand-in for one seed's run: SAC with a curve, MPC with its final evaluation only."""
    sac_curve = [
        {"timesteps": 500 * (i + 1), "train_seconds": 100.0 * (i + 1), "eval_seconds": 1.0,
         "mean_return": -1000.0 + 100.0 * i + seed, "std_return": 0.0, "returns": []}
        for i in range(4)
    ]  # fmt: skip
    rows = [
        {"algo": "MPC", "observations": "state", "timesteps": 2000, "mean_return": -200.0 - seed,
         "std_return": 1.0, "returns": [-200.0 - seed] * 2, "n_eval_episodes": 2,
         "train_seconds": 250.0 + seed, "eval_seconds": 9.0, "run_dir": None},
        {"algo": "SAC", "observations": "state", "timesteps": 2000,
         "mean_return": sac_curve[-1]["mean_return"], "std_return": 0.0, "returns": [-700.0] * 2,
         "n_eval_episodes": 2, "train_seconds": 400.0, "eval_seconds": 1.0, "run_dir": None,
         "curve": sac_curve},
    ]  # fmt: skip
    return ComparisonResult(env_id, 2000, rows=rows)


def test_summarise_seeds_and_plot_eval_curves(tmp_path) -> None:
    paths = []
    for seed in range(3):
        _seed_result(seed).save(tmp_path / f"s{seed}.json")
        paths.append(tmp_path / f"s{seed}.json")
    assert ComparisonResult.load(paths[1]).rows[0]["mean_return"] == -201.0
    summary = summarise_seeds(paths, at_seconds=251.0)  # paths or results alike
    mpc, sac = summary["MPC"], summary["SAC"]
    assert mpc["seeds"] == 3 and mpc["seed_means"] == [-200.0, -201.0, -202.0]
    assert mpc["worst_seed"] == -202.0 and mpc["median_train_seconds"] == 251.0
    assert mpc["iqm_episodes"] == pytest.approx(-201.0)
    point, low, high = mpc["iqm_seed_means"]
    assert low <= point <= high and point == pytest.approx(-201.0)
    # by 251 s SAC's every seed had been evaluated at 200 s (1,000 steps), not at 300 s
    assert sac["at_seconds"]["timesteps"] == [1000, 1000, 1000]
    assert sac["at_seconds"]["seed_means"] == [-900.0, -899.0, -898.0]
    # no curve: the final evaluation, reached by 251 s on seeds 0 and 1 (250, 251 s), not on 2
    np.testing.assert_array_equal(mpc["at_seconds"]["seed_means"], [-200.0, -201.0, np.nan])
    early = summarise_seeds([_seed_result(0)], at_seconds=50.0)["SAC"]["at_seconds"]
    assert np.isnan(early["seed_means"][0]) and early["timesteps"] == [0]

    assert plot_eval_curves(paths, tmp_path / "eval.png") == ["MPC", "SAC"]
    assert (tmp_path / "eval.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="results is empty"):
        summarise_seeds([])
    with pytest.raises(ValueError, match="results mix envs"):
        summarise_seeds([_seed_result(0), _seed_result(1, env_id="CartPole-v1")])
    with pytest.raises(ValueError, match="x='minutes' must be"):
        plot_eval_curves(paths, tmp_path / "x.png", x="minutes")
    assert not (tmp_path / "x.png").exists()
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="is not JSON"):
        ComparisonResult.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text('{"rows": []}')
    with pytest.raises(ValueError, match="lacks \\['env_id', 'total_timesteps'\\]"):
        ComparisonResult.load(tmp_path / "other.json")


def test_compare_state_env_uses_mlp(tmp_path) -> None:
    from stable_baselines3.common.policies import ActorCriticPolicy

    from ccmbrl.compare import _make_agent

    agent, env = _make_agent(
        "PPO", "CartPole-v1", "CartPole-v1", 64, 0, None, 0, "cpu", {}, {}, None, pixel=False
    )
    assert isinstance(agent.policy, ActorCriticPolicy)
    assert type(agent.policy.features_extractor).__name__ == "FlattenExtractor"
    env.close()
    mpc, env = _make_agent(
        "MPC", "CartPole-v1", "CartPole-v1", 1000, 0, None, 0, "cpu", {}, {}, None, pixel=False
    )
    assert type(mpc.world_model).__name__ == "MLP"
    assert (mpc.learning_starts, mpc.train_freq) == (400, 200)  # MPCAgent's own defaults
    env.close()


def test_default_algos() -> None:
    assert default_algos(PENDULUM) == ("MPC", "PPO", "SAC", "SAC-state")
    assert default_algos("ccmbrl/PixelCartPole-v1") == ("MPC", "PPO", "DQN", "DQN-state")
    assert set(default_algos(PENDULUM)) <= set(ALGOS)
    assert default_algos("Pendulum-v1") == ("MPC", "PPO", "SAC")
    assert default_algos("CartPole-v1") == ("MPC", "PPO", "DQN")


def test_read_curves_steps_and_seconds(tmp_path) -> None:
    """Wall time counts from the run's first event (the logger opening), steps are as logged."""
    import time

    from torch.utils.tensorboard import SummaryWriter

    root = tmp_path / "runs"
    writer = SummaryWriter(str(root / "A_1"))  # writes its first event now
    t0 = time.time()
    for i, (step, value) in enumerate([(100, -900.0), (200, -500.0), (300, -150.0)]):
        writer.add_scalar("rollout/ep_rew_mean", value, step, walltime=t0 + 10.0 * (i + 1))
    writer.add_scalar("other/tag", 1.0, 1)
    writer.close()
    SummaryWriter(str(root / "B_1")).close()  # a run that never logged the tag is skipped
    curves = read_curves(root)
    assert list(curves) == ["A_1"]
    np.testing.assert_array_equal(curves["A_1"]["steps"], [100, 200, 300])
    np.testing.assert_array_equal(curves["A_1"]["values"], [-900.0, -500.0, -150.0])
    np.testing.assert_allclose(curves["A_1"]["seconds"], [10.0, 20.0, 30.0], atol=1.0)
    assert plot_runs(root, tmp_path / "both.png", x=("steps", "seconds")) == ["A_1"]
    assert (tmp_path / "both.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="x='minutes' must be 'steps', 'seconds'"):
        plot_runs(root, tmp_path / "x.png", x="minutes")
    with pytest.raises(ValueError, match="no run under .* logged 'nope'"):
        read_curves(root, tag="nope")
    assert not (tmp_path / "x.png").exists()


def test_compare_bad_input(tmp_path) -> None:
    with pytest.raises(ValueError, match="unknown algo 'A2C'"):
        compare(PENDULUM, 10, algos=("A2C",), tensorboard_log=None)
    with pytest.raises(ValueError, match="SAC needs continuous actions"):
        compare("ccmbrl/PixelCartPole-v1", 10, algos=("SAC",), tensorboard_log=None)
    with pytest.raises(ValueError, match="DQN needs Discrete actions"):
        compare(PENDULUM, 10, algos=("DQN",), tensorboard_log=None)
    with pytest.raises(ValueError, match="total_timesteps"):
        compare(PENDULUM, 0)
    with pytest.raises(ValueError, match="already a state env: use SAC"):
        compare("Pendulum-v1", 10, algos=("SAC-state",), tensorboard_log=None)
    with pytest.raises(ValueError, match="algo_timesteps names 'SAC'"):
        compare("Pendulum-v1", 10, algos=("PPO",), algo_timesteps={"SAC": 5}, tensorboard_log=None)
    with pytest.raises(ValueError, match="is not a folder"):
        plot_runs(tmp_path / "missing", tmp_path / "x.png")
