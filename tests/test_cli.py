"""Tests of the ccmbrl command line: help, actionable errors (exit 2), thin subcommands."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ccmbrl import cli

SUBCOMMANDS = ["demo", "run", "collect", "train", "evaluate", "sweep", "compare"]


def run(capsys, *argv):
    try:
        code = cli.main(list(argv))
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_console_script_help():
    exe = Path(sys.executable).with_name("ccmbrl")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "ccmbrl.cli"]
    proc = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    for name in SUBCOMMANDS:
        assert name in proc.stdout


def test_python_m_ccmbrl_runs_the_cli():
    demo = subprocess.run([sys.executable, "-m", "ccmbrl", "demo", "--help"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert demo.returncode == 0 and demo.stdout.startswith("usage: ccmbrl demo")
    bad = subprocess.run([sys.executable, "-m", "ccmbrl", "no-such-command"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode == 2 and "invalid choice" in bad.stderr  # the CLI's parser answered


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_subcommand_help(capsys, name):
    code, out, _ = run(capsys, name, "--help")
    assert code == 0 and "usage: ccmbrl " + name in out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["sweep", "--env", "ccmbrl/PixelPendulm-v1", "--out", "{tmp}"], "unknown env id"),
        (["sweep", "--env", "ccmbrl/PixelPendulum-v1", "--betas", "0,x", "--out", "{tmp}"],
         "is not a number"),
        (["sweep", "--env", "ccmbrl/PixelPendulum-v1", "--betas", "0,-1", "--out", "{tmp}"],
         ">= 0"),
        (["sweep", "--env", "ccmbrl/PixelPendulum-v1", "--out", "{file}/sub"], "cannot write"),
        (["demo", "--out", "{file}/sub"], "cannot write"),
        (["collect", "--env", "Nope-v0", "--out", "{tmp}/d"], "unknown env id"),
        (["demo", "--env", "ccmbrl/PixelCartPol-v1", "--out", "{tmp}"], "unknown env id"),
        (["run", "{tmp}/missing.json"], "no spec file"),
        (["train", "--env", "ccmbrl/PixelPendulum-v1", "--data", "{tmp}/missing", "--out",
          "{tmp}/m.pt"], "does not exist"),
        (["evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "{tmp}/none.pt"],
         "does not exist"),
        (["evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "oracle", "--protocol",
          "cartpole"], "is for CartPole-v1"),
        (["collect", "--env", "ccmbrl/PixelPendulum-v1", "--env-kwarg", "dt", "--out", "{tmp}/d"],
         "KEY=VALUE"),
    ],
)  # fmt: skip
def test_actionable_errors_exit_2(capsys, tmp_path, argv, message):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    argv = [a.format(tmp=tmp_path, file=blocker) for a in argv]
    code, _, err = run(capsys, *argv)
    assert code == 2
    assert message in err
    assert "Traceback" not in err


def test_evaluate_oracle_prints_json(capsys):
    code, out, _ = run(
        capsys, "evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "oracle",
        "--protocol", "pendulum-balance", "--planner", "random", "--horizon", "3",
        "--starts", "1", "--steps", "4", "-q",
    )  # fmt: skip
    assert code == 0
    report = json.loads(out)
    assert report["protocol"] == "pendulum-balance" and 0 <= report["time_in_goal"] <= 1


def test_collect_train_evaluate_chain(capsys, tmp_path):
    data, model = tmp_path / "data", tmp_path / "m.pt"
    code, out, _ = run(capsys, "collect", "--env", "ccmbrl/PixelPendulum-v1", "--n", "64",
                       "--out", str(data), "-q")  # fmt: skip
    assert code == 0 and "64 transitions" in out
    code, out, _ = run(
        capsys, "train", "--env", "ccmbrl/PixelPendulum-v1", "--data", str(data), "--epochs", "1",
        "--batch-size", "32", "--beta", "0.5", "--tensorboard-log", str(tmp_path / "runs"),
        "--out", str(model), "-q",
    )  # fmt: skip
    assert code == 0 and model.exists() and any((tmp_path / "runs").iterdir())
    code, out, _ = run(
        capsys, "evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", str(model),
        "--planner", "random", "--horizon", "2", "--starts", "1", "--steps", "3",
        "--data", str(data), "-q",
    )  # fmt: skip
    assert code == 0
    report = json.loads(out)
    assert {"mpc_cost", "return", "time_in_goal", "log_det_W", "log_min_eig_W"} <= set(report)


def test_train_at_beta_zero_still_logs_controllability(capsys, tmp_path):
    """One meaning of β = 0 everywhere: the plugin stays, measured without gradients."""
    model = tmp_path / "m.pt"
    code, out, err = run(
        capsys, "train", "--env", "ccmbrl/PixelPendulum-v1", "--n", "32", "--epochs", "1",
        "--batch-size", "16", "--beta", "0", "--tensorboard-log", str(tmp_path / "runs"),
        "--out", str(model), "-q",
    )  # fmt: skip
    assert code == 0, err
    last = json.loads(out.split("last epoch: ", 1)[1])
    # the default model (FrameAE) applies the plugin in its dynamics refit: keys "dynamics/..."
    prefix = next(k for k in last if k.endswith("controllability/beta"))[: -len("beta")]
    assert last[prefix + "beta"] == 0.0 and prefix + "log_det_W" in last


def test_evaluate_takes_the_presets_scoring_settings():
    parser = cli.build_parser()
    args = parser.parse_args(["evaluate", "--env", "ccmbrl/PixelCartPole-v1", "--model", "oracle"])
    cfg = cli.eval_config(args, "ccmbrl/PixelCartPole-v1")
    from ccmbrl.sweep import PRESETS

    preset = PRESETS["ccmbrl/PixelCartPole-v1"]
    assert (cfg.eval_protocol, cfg.state_R, cfg.planner) == ("cartpole", 1.0, "cem")
    assert cfg.planner_kwargs == preset.planner_kwargs and cfg.n_starts == preset.n_starts
    # another planner does not inherit the preset's CEM settings; flags win
    args = parser.parse_args([
        "evaluate", "--env", "ccmbrl/PixelCartPole-v1", "--model", "m.pt", "--planner", "mppi",
        "--horizon", "7", "--state-r", "0.5",
    ])  # fmt: skip
    cfg = cli.eval_config(args, "ccmbrl/PixelCartPole-v1")
    assert (cfg.planner, cfg.planner_kwargs, cfg.state_R) == ("mppi", {"horizon": 7}, 0.5)
    # another protocol brings its own start count
    args = parser.parse_args([
        "evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "m.pt",
        "--protocol", "pendulum-swingup",
    ])  # fmt: skip
    assert cli.eval_config(args, "ccmbrl/PixelPendulum-v1").n_starts == 10


def test_sweep_budget_flags_reach_the_config(capsys, tmp_path, monkeypatch):
    import ccmbrl.sweep as sweep

    seen = {}

    def fake_run_sweep(env_id, betas, **kwargs):
        seen.update(kwargs, env_id=env_id, betas=betas)
        return {"summary": [], "paths": {}, "reused": 0, "cells": 2, "wall_s": 1.0}

    monkeypatch.setattr(sweep, "run_sweep", fake_run_sweep)
    code, _, err = run(
        capsys, "sweep", "--env", "ccmbrl/PixelPendulum-v1", "--betas", "0,0.5", "--out",
        str(tmp_path / "s"), "--batch-size", "16", "--lr", "0.005", "--n-train", "123", "-q",
        "--fresh", "--threads", "2",
    )  # fmt: skip
    assert code == 0, err
    assert seen["fresh"] is True and seen["threads"] == 2
    cfg = seen["config"]
    assert (cfg.batch_size, cfg.lr, cfg.n_train) == (16, 0.005, 123)
    assert seen["betas"] == [0.0, 0.5]
    # without the flags, the preset's values stand (pendulum: batch 32, lr 2e-3)
    code, _, err = run(
        capsys, "sweep", "--env", "ccmbrl/PixelPendulum-v1", "--out", str(tmp_path / "t"), "-q"
    )
    assert code == 0, err
    assert (seen["config"].batch_size, seen["config"].lr) == (32, 2e-3)


def test_sweep_paper_preset_is_scratch_and_model_kwargs_add_to_it(capsys, tmp_path, monkeypatch):
    import ccmbrl.sweep as sweep

    seen = {}

    def fake_run_sweep(env_id, betas, **kwargs):
        seen.update(kwargs, env_id=env_id)
        return {"summary": [], "paths": {}, "reused": 0, "cells": 2, "wall_s": 1.0}

    monkeypatch.setattr(sweep, "run_sweep", fake_run_sweep)
    code, _, err = run(
        capsys, "sweep", "--preset", "paper", "--betas", "0,0.5", "--out", str(tmp_path / "s"),
        "--model-kwarg", "velocity_scale=2.0", "--loss-kwarg", "target=-20", "-q",
    )  # fmt: skip
    assert code == 0, err
    assert seen["protocol"] == "scratch" and seen["env_id"] == "ccmbrl/PixelPendulum-v1"
    kwargs = seen["config"].model_kwargs
    # the flag changes one argument; the preset's others stand
    assert kwargs["velocity_scale"] == 2.0
    assert (kwargs["architecture"], kwargs["transition_gradient"]) == ("frames", "stop")
    assert seen["config"].loss_kwargs == {"target": -20}


@pytest.mark.parametrize("quick", [False, True])
def test_sweep_grid_defaults_and_quick_grid(capsys, tmp_path, monkeypatch, quick):
    import ccmbrl.sweep as sweep

    seen = {}

    def fake_run_sweep(env_id, betas, **kwargs):
        seen.update(kwargs, betas=list(betas))
        return {"summary": [], "paths": {}, "reused": 0, "cells": 2, "wall_s": 1.0}

    monkeypatch.setattr(sweep, "run_sweep", fake_run_sweep)
    flags = ["--quick"] if quick else []
    code, _, err = run(capsys, "sweep", "--preset", "paper", "--out", str(tmp_path / "s"), "-q",
                       *flags)  # fmt: skip
    assert code == 0, err
    grid = sweep.QUICK_GRID if quick else sweep.DEFAULT_GRID
    assert seen["betas"] == list(grid["betas"]) and seen["seeds"] == grid["seeds"]
    assert (seen["config"].epochs_base == sweep.QUICK["epochs_base"]) is quick
    # given flags win over either grid
    code, _, err = run(capsys, "sweep", "--preset", "paper", "--out", str(tmp_path / "t"), "-q",
                       "--betas", "0,0.05", "--seeds", "4", *flags)  # fmt: skip
    assert code == 0, err
    assert seen["betas"] == [0.0, 0.05] and seen["seeds"] == 4


def test_version(capsys):
    from ccmbrl import __version__

    code, out, _ = run(capsys, "--version")
    assert code == 0 and out.strip() == f"ccmbrl {__version__}"


@pytest.mark.parametrize(
    "name, expected",
    [
        ("train", ["(default: the recipe's)", "{models}",
                   "(default: the one MPCAgent builds for the env: FrameAE for pixels",
                   "--seed SEED", "seed of data", "ln λmin W", "(default: log_det)"]),
        ("evaluate", ["(default: the sweep preset's, with its settings)", "seed of the start"]),
        ("collect", ["{uniform,rollout}", "(default: uniform)", "(default: 15000)"]),
        ("sweep", ["{finetune,refit,scratch}", "--preset", "--fresh", "{local,ray}"]),
        ("demo", ["--threads N|auto", "(default: auto)", "(default: demo_out)"]),
    ],
)  # fmt: skip
def test_help_shows_defaults_and_choices(capsys, name, expected):
    code, out, _ = run(capsys, name, "--help")
    assert code == 0
    flat = " ".join(out.split())  # argparse wraps lines
    from ccmbrl.models import MODELS
    from ccmbrl.planning import PLANNERS

    for text in expected:
        text = text.replace("{models}", ", ".join(sorted(MODELS)))
        assert text in flat, f"{text!r} missing from `ccmbrl {name} --help`"
    if name == "evaluate":  # every registered planner is offered
        assert ", ".join(sorted(PLANNERS)) in flat
    assert "(default: None)" not in flat and "(default: False)" not in flat


def test_model_and_planner_names_are_case_insensitive(capsys):
    parser = cli.build_parser()
    args = parser.parse_args(["train", "--env", "x", "--model", "e2c", "--out", "m.pt"])
    assert args.model == "E2C"
    args = parser.parse_args(["evaluate", "--env", "x", "--model", "m.pt", "--planner", "CEM"])
    assert args.planner == "cem"
    code, _, err = run(capsys, "train", "--env", "x", "--model", "e3c", "--out", "m.pt")
    assert code == 2 and "invalid choice: 'e3c'" in err and "E2C" in err


def test_threads_flag(capsys):
    import torch

    parser = cli.build_parser()
    assert parser.parse_args(["demo"]).threads == "auto"
    assert parser.parse_args(["demo", "--threads", "2"]).threads == 2
    code, _, err = run(capsys, "demo", "--threads", "0")
    assert code == 2 and "positive integer or 'auto'" in err
    code, out, _ = run(
        capsys, "evaluate", "--env", "ccmbrl/PixelPendulum-v1", "--model", "oracle",
        "--protocol", "pendulum-balance", "--planner", "random", "--horizon", "2",
        "--starts", "1", "--steps", "2", "-q", "--threads", "2",
    )  # fmt: skip
    assert code == 0 and torch.get_num_threads() == 2  # (conftest sets 1 again after the test)


def test_demo_hands_its_flags_to_run_demo(capsys, tmp_path, monkeypatch):
    import ccmbrl.demo as demo

    seen = {}

    def fake_run_demo(out, cfg, **kwargs):
        seen.update(out=out, cfg=cfg, **kwargs)
        return {}

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    argv = ["demo", "--out", str(tmp_path / "d"), "--quick", "--seed", "3", "--beta", "0.5", "-q"]
    code, _, err = run(capsys, *argv)
    assert code == 0, err
    cfg = seen["cfg"]
    assert (cfg.seed, cfg.beta) == (3, 0.5) and cfg.n_train == demo.DemoConfig.quick().n_train
    assert seen["out"] == tmp_path / "d" and seen["progress_bar"] is False


def test_demo_runs_on_the_pixel_cartpole(capsys, tmp_path):
    # the env's own protocol (cartpole) and horizon; the oracle row as the reference
    code, out, err = run(capsys, "demo", "--env", "ccmbrl/PixelCartPole-v1", "--quick",
                         "--out", str(tmp_path), "-q")  # fmt: skip
    assert code == 0, err
    payload = json.loads((tmp_path / "results.json").read_text())
    assert payload["protocol"] == "cartpole" and payload["config"]["dt"] is None
    assert payload["horizon"] == 50  # CartPole's 1 s look-ahead at tau = 0.02
    rows = [r["model"] for r in payload["results"]]
    assert rows[0] == "StateOracle (true dynamics)" and len(rows) == 4
    assert all(len(r["time_in_goal_per_start"]) == 2 for r in payload["results"])
    assert "of StateOracle" in (tmp_path / "summary.md").read_text()


def test_run_writes_the_result_of_a_spec(capsys, tmp_path):
    from ccmbrl.experiment import EnvSpec, ExperimentSpec, ModelSpec, ProtocolSpec

    spec = ExperimentSpec(env=EnvSpec("ccmbrl/PixelAcrobot-v1"), model=ModelSpec("random"),
                          protocol=ProtocolSpec(n_starts=2, steps=4), seeds=[0, 1])  # fmt: skip
    path = spec.save(tmp_path / "spec.json")
    code, out, err = run(capsys, "run", str(path), "-q")
    assert code == 0, err
    result = json.loads((tmp_path / "spec.result.json").read_text())
    assert ExperimentSpec.from_dict(result["spec"]) == spec
    assert [r["seed"] for r in result["rows"]] == [0, 1]
    assert all(r["lengths"] == [4, 4] and r["protocol"] == "episodes" for r in result["rows"])
    assert "seed 1:" in out


def test_run_refuses_a_spec_with_an_unknown_key(capsys, tmp_path):
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"model": {"name": "MLP", "epoch": 3}}))
    code, _, err = run(capsys, "run", str(path))
    assert code == 2 and "unknown key 'epoch' in spec.model" in err and "'epochs'" in err
    assert not (tmp_path / "spec.result.json").exists()


def test_compare_writes_table_runs_and_curves(capsys, tmp_path):
    """``ccmbrl compare`` passes per-agent budgets, MPC and env arguments and the evaluation
    frequency, and draws curves.png and eval_curves.png."""
    planner = json.dumps({"num_samples": 16, "num_elites": 4, "iterations": 1})
    code, out, err = run(
        capsys, "compare", "--env", "Pendulum-v1", "--env-kwarg", "max_episode_steps=16",
        "--algos", "MPC,PPO", "--timesteps", "48", "--algo-timesteps", "MPC=32",
        "--mpc-kwarg", "horizon=3", "--mpc-kwarg", f"planner_kwargs={planner}",
        "--mpc-kwarg", "n_epochs=1", "--episodes", "2", "--out", str(tmp_path / "c"), "-q",
        "--eval-freq", "16",
    )  # fmt: skip
    assert code == 0, err
    saved = json.loads((tmp_path / "c" / "compare.json").read_text())
    assert [(r["algo"], r["timesteps"]) for r in saved["rows"]] == [("MPC", 32), ("PPO", 48)]
    assert [len(r["curve"]) for r in saved["rows"]] == [2, 3]  # every 16 steps
    assert (tmp_path / "c" / "curves.png").stat().st_size > 1000
    assert (tmp_path / "c" / "eval_curves.png").stat().st_size > 1000
    assert "curves.png" in out and "eval_curves.png" in out


@pytest.mark.parametrize(
    "flag, item, message",
    [
        ("--algo-timesteps", "MPC:32", "is not ALGO=STEPS: write e.g. MPC=5000"),
        ("--mpc-kwarg", "refit_growth", "is not KEY=VALUE: write e.g. --mpc-kwarg refit_growth"),
    ],
)
def test_compare_bad_flags(capsys, tmp_path, flag, item, message):
    code, _, err = run(capsys, "compare", "--env", "Pendulum-v1", flag, item,
                       "--out", str(tmp_path / "c"))  # fmt: skip
    assert code == 2 and message in err
    assert not (tmp_path / "c" / "compare.json").exists()
