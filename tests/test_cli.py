"""Tests of the ccmbrl command line: help, actionable errors (exit 2), thin subcommands."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ccmbrl import cli

SUBCOMMANDS = ["demo", "collect", "train", "evaluate", "sweep", "compare"]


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
         "≥ 0"),
        (["sweep", "--env", "ccmbrl/PixelPendulum-v1", "--out", "{file}/sub"], "cannot write"),
        (["demo", "--out", "{file}/sub"], "cannot write"),
        (["collect", "--env", "Nope-v0", "--out", "{tmp}/d"], "unknown env id"),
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


def test_sweep_budget_flags_reach_the_config(capsys, tmp_path, monkeypatch):
    import ccmbrl.sweep as sweep

    seen = {}

    def fake_run_sweep(env_id, betas, **kwargs):
        seen.update(kwargs, env_id=env_id, betas=betas)
        return {"summary": [], "paths": {}}

    monkeypatch.setattr(sweep, "run_sweep", fake_run_sweep)
    code, _, err = run(
        capsys, "sweep", "--env", "ccmbrl/PixelPendulum-v1", "--betas", "0,0.5", "--out",
        str(tmp_path / "s"), "--batch-size", "16", "--lr", "0.005", "--n-train", "123", "-q",
    )  # fmt: skip
    assert code == 0, err
    cfg = seen["config"]
    assert (cfg.batch_size, cfg.lr, cfg.n_train) == (16, 0.005, 123)
    assert seen["betas"] == [0.0, 0.5]
    # without the flags, the preset's values stand (pendulum: batch 32, lr 2e-3)
    code, _, err = run(
        capsys, "sweep", "--env", "ccmbrl/PixelPendulum-v1", "--out", str(tmp_path / "t"), "-q"
    )
    assert code == 0, err
    assert (seen["config"].batch_size, seen["config"].lr) == (32, 2e-3)
