"""Tests of ccmbrl.sweep: protocols, resumability, the report files, the Ray backend."""

import csv
import json
import math

import pytest

from ccmbrl import sweep
from ccmbrl.sweep import make_config, mean_ci, parse_betas, run_sweep, summarize

ENV = "ccmbrl/PixelPendulum-v1"


def tiny_config(**kw):
    base = dict(
        n_train=64, n_eval_data=32, epochs_base=1, epochs_finetune=1, batch_size=64,
        n_starts=1, eval_steps=3, n_pred=2, k_max=3, planner="random",
        planner_kwargs={"num_samples": 8},
    )  # fmt: skip
    base.update(kw)
    return make_config(ENV, **base)


@pytest.fixture(scope="module")
def finetune_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    result = run_sweep(
        ENV, [0.0, 0.5], seeds=1, out=out, config=tiny_config(), workers=1, progress_bar=False
    )
    return out, result


def test_parse_betas():
    assert parse_betas("0,0.0005,0.5,5") == [0.0, 0.0005, 0.5, 5.0]
    for bad, msg in [("0,a", "not a number"), ("0,-1", "≥ 0"), ("0,0.5,0.5", "duplicates"),
                     ("0,nan", "finite"), ("", "not a number")]:  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            parse_betas(bad)


def test_presets():
    p = make_config(ENV)
    assert p.env_kwargs == {"dt": 0.1} and p.state_R == 0.01  # the paper's dt and R
    assert p.eval_protocol == "pendulum-hanging"
    c = make_config("ccmbrl/PixelCartPole-v1")
    assert (c.state_R, c.batch_size, c.lr, c.eval_protocol) == (1.0, 64, 1e-4, "cartpole")
    q = make_config(ENV, quick=True)
    assert q.n_train < p.n_train and q.epochs_base < p.epochs_base
    with pytest.raises(ValueError, match="unknown sweep settings"):
        make_config(ENV, epochs=3)


def test_mean_ci_t_based():
    m, h = mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and h == pytest.approx(4.302653 / math.sqrt(3), rel=1e-5)
    m1, h1 = mean_ci([5.0])
    assert m1 == 5.0 and math.isnan(h1)


def test_summarize_paired_difference():
    rows = [
        {"beta": 0.0, "seed": 0, "mpc_cost": 10.0},
        {"beta": 0.0, "seed": 1, "mpc_cost": 20.0},
        {"beta": 0.5, "seed": 0, "mpc_cost": 9.0},
        {"beta": 0.5, "seed": 1, "mpc_cost": 18.0},
    ]
    s = {e["beta"]: e for e in summarize(rows, ["mpc_cost"])}
    assert s[0.5]["mpc_cost"] == 13.5 and s[0.5]["mpc_cost_diff"] == -1.5
    assert s[0.5]["mpc_cost_rel"] == pytest.approx(-10.0)  # paired: -10% on each seed
    assert s[0.5]["mpc_cost_rel_ci"] == pytest.approx(0.0)
    assert s[0.0]["mpc_cost_diff"] == 0.0


def test_finetune_sweep_outputs(finetune_sweep):
    out, result = finetune_sweep
    assert (out / "models" / "seed0" / "base.pt").exists()  # the β = 0 base model
    with open(out / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(float(r["beta"]), int(r["seed"])) for r in rows] == [(0.0, 0), (0.5, 0)]
    cols = rows[0].keys()
    for c in ["beta", "seed", "mpc_cost", "return", "time_in_goal", "log_det_W",
              "log_min_eig_W", "pred_error_1", "pred_error_3", "pred_state_error_3"]:  # fmt: skip
        assert c in cols
    assert all(math.isfinite(float(r["mpc_cost"])) for r in rows)
    summary = (out / "summary.md").read_text()
    assert "| 0.5 | 1 |" in summary and "StateOracle" in summary
    for name in ["beta_sweep.png", "strip.png", "oracle.json", "config.json"]:
        assert (out / name).stat().st_size > 0
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == ["base_seed0", "beta0.5_seed0", "beta0_seed0"]
    assert all(any(p.glob("events.out.tfevents*")) for p in (out / "runs").iterdir())
    assert set(result["paths"]) >= {"results", "summary", "figure", "strip"}


def test_sweep_resumes_without_recomputing(finetune_sweep, monkeypatch):
    out, result = finetune_sweep
    before = (out / "cells" / "beta0.5_seed0.json").read_text()

    def boom(spec):
        raise AssertionError(f"cell {spec['beta']} recomputed")

    monkeypatch.setattr(sweep, "run_cell", boom)
    monkeypatch.setattr(sweep, "run_base", boom)
    again = run_sweep(
        ENV, [0.0, 0.5], seeds=1, out=out, config=tiny_config(), workers=1, progress_bar=False
    )
    assert (out / "cells" / "beta0.5_seed0.json").read_text() == before
    assert [r["mpc_cost"] for r in again["rows"]] == [r["mpc_cost"] for r in result["rows"]]


def test_scratch_protocol_and_resume_of_a_missing_cell(tmp_path):
    cfg = tiny_config()
    run_sweep(ENV, [0.0], seeds=1, out=tmp_path, protocol="scratch", config=cfg, workers=1,
              oracle=False, progress_bar=False)  # fmt: skip
    assert not (tmp_path / "models" / "seed0" / "base.pt").exists()
    first = json.loads((tmp_path / "cells" / "beta0_seed0.json").read_text())
    res = run_sweep(ENV, [0.0, 0.05], seeds=1, out=tmp_path, protocol="scratch", config=cfg,
                    workers=1, oracle=False, progress_bar=False)  # fmt: skip
    assert [r["beta"] for r in res["rows"]] == [0.0, 0.05]
    assert res["rows"][0] == first  # the finished cell was kept, only β = 0.05 was run


def test_run_sweep_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="protocol"):
        run_sweep(ENV, [0.0], out=tmp_path, protocol="nope")
    with pytest.raises(ValueError, match="backend"):
        run_sweep(ENV, [0.0], out=tmp_path, backend="slurm")
    with pytest.raises(ValueError, match="≥ 0"):
        run_sweep(ENV, "0,-2", out=tmp_path)


@pytest.mark.slow
def test_ray_backend_on_local_two_cpu_ray(tmp_path):
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.tune")
    try:
        res = run_sweep(ENV, [0.0, 0.5], seeds=1, out=tmp_path, config=tiny_config(),
                        protocol="scratch", backend="ray", workers=2, oracle=False,
                        progress_bar=False)  # fmt: skip
    finally:
        ray.shutdown()
    assert [(r["beta"], r["seed"]) for r in res["rows"]] == [(0.0, 0), (0.5, 0)]
    assert (tmp_path / "results.csv").exists() and any((tmp_path / "ray").iterdir())
