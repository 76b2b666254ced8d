"""Tests of ccmbrl.sweep: protocols, honest caches, the report files, the Ray backend."""

import csv
import dataclasses
import json
import math
import os

import pytest

from ccmbrl import sweep
from ccmbrl.report import summarize
from ccmbrl.sweep import CacheMismatchError, make_config, parse_betas, run_sweep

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
    for bad, msg in [("0,a", "not a number"), ("0,-1", ">= 0"), ("0,0.5,0.5", "duplicates"),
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


def test_summarize_paired_iqm_and_probability_of_improvement():
    rows = [
        {"beta": 0.0, "seed": 0, "mpc_cost": 10.0, "mpc_cost_per_start": [10.0, 10.0, 10.0]},
        {"beta": 0.0, "seed": 1, "mpc_cost": 20.0, "mpc_cost_per_start": [20.0, 20.0, 20.0]},
        {"beta": 0.5, "seed": 0, "mpc_cost": 9.0, "mpc_cost_per_start": [9.0, 9.0, 9.0]},
        {"beta": 0.5, "seed": 1, "mpc_cost": 18.0, "mpc_cost_per_start": [18.0, 18.0, 18.0]},
    ]
    s = {e["beta"]: e for e in summarize(rows, ["mpc_cost"])}
    assert s[0.5]["episodes"] == 6 and s[0.5]["n"] == 2
    # IQM of 6 episodes: cut one from each end -> mean of (9, 9, 18, 18)
    assert s[0.5]["mpc_cost"] == pytest.approx(13.5)
    assert s[0.5]["mpc_cost_rel"] == pytest.approx(-10.0)  # paired: -10% on each seed
    assert s[0.5]["mpc_cost_rel_lo"] <= -10.0 <= s[0.5]["mpc_cost_rel_hi"]
    assert s[0.5]["p_improve"] == 1.0 and s[0.0]["p_improve"] == 0.5  # ties count ½
    assert s[0.0]["mpc_cost_rel"] == 0.0


def test_one_seed_still_gets_an_interval_over_start_states():
    rows = [
        {"beta": 0.0, "seed": 0, "mpc_cost": 10.0, "mpc_cost_per_start": [8.0, 10.0, 12.0, 9.0]},
        {"beta": 0.5, "seed": 0, "mpc_cost": 9.0, "mpc_cost_per_start": [7.0, 10.0, 10.0, 8.0]},
    ]
    e = summarize(rows)[1]
    assert e["n"] == 1 and e["episodes"] == 4
    assert math.isfinite(e["mpc_cost_rel_lo"]) and e["mpc_cost_rel_lo"] < e["mpc_cost_rel_hi"]
    assert e["p_improve"] == pytest.approx((1 + 0.5 + 1 + 1) / 4)
    assert math.isnan(e["log_det_W_lo"])  # one model per seed: no interval from one seed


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
    assert "| 0.5 | 1 | 1 |" in summary and "StateOracle" in summary
    assert "0 of 2 cells reused" in summary and "s training" in summary
    for name in ["beta_sweep.png", "paired.png", "strip.png", "oracle.json", "config.json"]:
        assert (out / name).stat().st_size > 0
    assert "![paired Δ time in goal vs β = 0](paired.png)" in summary
    runs = sorted(p.name for p in (out / "runs").iterdir())
    assert runs == ["base_seed0", "beta0.5_seed0", "beta0_seed0"]
    assert all(any(p.glob("events.out.tfevents*")) for p in (out / "runs").iterdir())
    assert set(result["paths"]) >= {"results", "summary", "figure", "paired", "strip"}


def test_sweep_resumes_without_recomputing(finetune_sweep, monkeypatch, capsys):
    out, result = finetune_sweep
    before = (out / "cells" / "beta0.5_seed0.json").read_text()
    own = {r["beta"]: (r["train_s"], r["eval_s"]) for r in result["rows"]}

    def boom(spec):
        raise AssertionError(f"cell {spec['beta']} recomputed")

    monkeypatch.setattr(sweep, "run_cell", boom)
    monkeypatch.setattr(sweep, "run_base", boom)
    again = run_sweep(
        ENV, [0.0, 0.5], seeds=1, out=out, config=tiny_config(), workers=1, progress_bar=False
    )
    assert "2 of 2 cells reused" in capsys.readouterr().out
    assert again["reused"] == 2 and again["cells"] == 2
    assert (out / "cells" / "beta0.5_seed0.json").read_text() == before
    assert [r["mpc_cost"] for r in again["rows"]] == [r["mpc_cost"] for r in result["rows"]]
    # each cell keeps its own wall time, not the (near-zero) time of the run that reused it
    assert {r["beta"]: (r["train_s"], r["eval_s"]) for r in again["rows"]} == own
    assert "2 of 2 cells reused" in (out / "summary.md").read_text()


def test_cells_carry_the_hash_of_their_settings(finetune_sweep):
    out, _ = finetune_sweep
    row = json.loads((out / "cells" / "beta0.5_seed0.json").read_text())
    want = sweep.cell_settings(tiny_config(), "finetune", 0.5, 0)
    assert row["settings"] == want and row["settings_hash"] == sweep.settings_hash(want)
    assert len(row["mpc_cost_per_start"]) == tiny_config().n_starts
    for meta in ["data/train_seed0.settings.json", "models/seed0/base.json"]:
        assert json.loads((out / meta).read_text())["hash"]


def test_other_settings_are_refused_naming_them(finetune_sweep, monkeypatch):
    out, _ = finetune_sweep
    monkeypatch.setattr(sweep, "run_cell", lambda spec: pytest.fail("must refuse before work"))
    before = (out / "config.json").read_text()
    with pytest.raises(CacheMismatchError, match=r"n_train: 64 → 48.*--fresh") as err:
        run_sweep(ENV, [0.0, 0.5], seeds=1, out=out, config=tiny_config(n_train=48),
                  workers=1, progress_bar=False)  # fmt: skip
    assert "epochs" not in str(err.value)  # only the settings that differ are named
    assert (out / "config.json").read_text() == before  # nothing rewritten to claim otherwise


def test_fresh_recomputes_only_what_differs(tmp_path, capsys):
    cfg = tiny_config(epochs_finetune=1)
    kw = dict(seeds=1, out=tmp_path, protocol="finetune", workers=1, oracle=False,
              progress_bar=False)  # fmt: skip
    run_sweep(ENV, [0.0, 0.5], config=cfg, **kw)
    base = (tmp_path / "models" / "seed0" / "base.json").read_text()
    capsys.readouterr()
    with pytest.raises(CacheMismatchError, match=r"epochs_finetune: 1 → 2"):
        run_sweep(ENV, [0.0, 0.5], config=tiny_config(epochs_finetune=2), **kw)
    res = run_sweep(ENV, [0.0, 0.5], config=tiny_config(epochs_finetune=2), fresh=True, **kw)
    assert "0 of 2 cells reused" in capsys.readouterr().out and res["reused"] == 0
    # the base model's settings did not change: it was kept
    assert (tmp_path / "models" / "seed0" / "base.json").read_text() == base
    row = json.loads((tmp_path / "cells" / "beta0.5_seed0.json").read_text())
    assert row["settings"]["epochs_finetune"] == 2


def test_old_cells_without_settings_are_refused(tmp_path):
    cfg = tiny_config()
    run_sweep(ENV, [0.0], seeds=1, out=tmp_path, protocol="scratch", config=cfg, workers=1,
              oracle=False, progress_bar=False)  # fmt: skip
    path = tmp_path / "cells" / "beta0_seed0.json"
    row = json.loads(path.read_text())
    del row["settings"]
    path.write_text(json.dumps(row))
    with pytest.raises(CacheMismatchError, match="no recorded settings"):
        run_sweep(ENV, [0.0], seeds=1, out=tmp_path, protocol="scratch", config=cfg, workers=1,
                  oracle=False, progress_bar=False)  # fmt: skip


def test_eval_is_logged_on_the_runs_update_axis(finetune_sweep):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, _ = finetune_sweep
    acc = EventAccumulator(str(out / "runs" / "beta0.5_seed0"))
    acc.Reload()
    updates = [e.step for e in acc.Scalars("train/n_updates")]
    evals = [e.step for e in acc.Scalars("eval/mpc_cost")]
    assert evals == [max(updates)]  # the evaluation sits after the run's last update


def _record_progress(monkeypatch) -> list:
    """Replace tqdm by a bar that records its total and every update; returns the record."""
    seen = []

    class Bar:
        def __init__(self, total=None, **kw):
            seen.append(["total", total])

        def update(self, n=1):
            seen.append(n)

        def set_postfix_str(self, text):
            pass

        def close(self):
            pass

    monkeypatch.setattr("tqdm.auto.tqdm", Bar)
    return seen


def test_progress_counts_epochs_and_evaluations(tmp_path, monkeypatch):
    seen = _record_progress(monkeypatch)
    cfg = tiny_config(epochs_base=2, epochs_finetune=1)
    run_sweep(ENV, [0.0, 0.5], seeds=1, out=tmp_path, config=cfg, workers=1, oracle=False,
              progress_bar=True, verbose=0)  # fmt: skip
    total = 2 + 2 * (1 + 1)  # base epochs, then (epochs + evaluation) per cell
    assert seen[0] == ["total", total] and sum(x for x in seen[1:]) == total


def test_scratch_protocol_and_resume_of_a_missing_cell(tmp_path):
    cfg = tiny_config()
    run_sweep(ENV, [0.0], seeds=1, out=tmp_path, protocol="scratch", config=cfg, workers=1,
              oracle=False, progress_bar=False)  # fmt: skip
    assert not (tmp_path / "models" / "seed0" / "base.pt").exists()
    first = json.loads((tmp_path / "cells" / "beta0_seed0.json").read_text())
    res = run_sweep(ENV, [0.0, 0.05], seeds=1, out=tmp_path, protocol="scratch", config=cfg,
                    workers=1, oracle=False, progress_bar=False)  # fmt: skip
    assert [r["beta"] for r in res["rows"]] == [0.0, 0.05]
    first.pop("settings")  # rows handed to the report carry the hash, not the whole settings
    assert res["rows"][0] == first  # the finished cell was kept, only β = 0.05 was run


def test_run_sweep_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="protocol"):
        run_sweep(ENV, [0.0], out=tmp_path, protocol="nope")
    with pytest.raises(ValueError, match="backend"):
        run_sweep(ENV, [0.0], out=tmp_path, backend="slurm")
    with pytest.raises(ValueError, match=">= 0"):
        run_sweep(ENV, "0,-2", out=tmp_path)


@pytest.mark.slow
def test_ray_backend_on_local_two_cpu_ray(tmp_path):
    # Ray is an opt-in extra (ccmbrl[ray]); CI (.ci/run) installs it and sets CCMBRL_REQUIRE_RAY
    if os.environ.get("CCMBRL_REQUIRE_RAY"):
        import ray
        import ray.tune  # noqa: F401
    else:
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


def test_report_does_not_import_the_sweep_nor_know_its_layout():
    import ast
    from pathlib import Path

    from ccmbrl import report

    tree = ast.parse(Path(report.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    assert not any(m and m.startswith("ccmbrl.sweep") for m in imported)
    text = Path(report.__file__).read_text()
    for folder in ("models", "cells", "data", "runs"):  # the folder layout is the sweep's
        assert f'/ "{folder}"' not in text


def test_beta_sweep_figure_has_legend_seed_count_and_a_tick_per_beta(monkeypatch, tmp_path):
    import ccmbrl.evaluation.figures as figures
    from ccmbrl.report import plot_beta_sweep

    figs = []
    monkeypatch.setattr(figures, "save_figure", lambda fig, path: figs.append(fig) or path)
    rows = [
        {"beta": b, "seed": s, "mpc_cost": 10.0 + b + s, "log_min_eig_W": -5.0 + b,
         "mpc_cost_per_start": [10.0 + b + s, 11.0 + b]}
        for b in (0.0, 0.0005, 0.5, 5.0) for s in (0, 1, 2)
    ]  # fmt: skip
    plot_beta_sweep(summarize(rows), tmp_path / "b.png", title="pendulum")
    ax = figs[0].axes[0]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert any("MPC cost" in t for t in labels) and any("λmin" in t for t in labels)
    assert "3 seeds" in ax.get_title() and "IQM" in ax.get_title()
    assert [t.get_text() for t in ax.get_xticklabels()] == ["0", "0.0005", "0.5", "5"]


def test_settings_compare_as_they_read_back_from_json():
    cfg = tiny_config(planner_kwargs={"num_samples": 8, "shape": (2, 3)})
    s = sweep.cell_settings(cfg, "finetune", 0.5, 0)
    assert s == json.loads(json.dumps(s)) and s["planner_kwargs"]["shape"] == [2, 3]
    assert sweep.settings_hash(s) == sweep.settings_hash(dict(reversed(list(s.items()))))


def test_the_cache_records_a_stack_deeper_than_two_frames():
    from ccmbrl.sweep.layout import _base_settings, _data_settings

    car = sweep.make_config("ccmbrl/PixelMountainCarContinuous-v0")  # stacks five frames
    pend = sweep.make_config("ccmbrl/PixelPendulum-v1")
    for settings in (sweep.cell_settings(car, "finetune", 0.0, 0), _base_settings(car, 0),
                     _data_settings(car, 0, "train")):  # fmt: skip
        assert settings["env_kwargs"]["frames"] == 5  # never a two-frame cell reused for five
    # two frames (every result before the deeper stacks) leave the settings and hashes as they were
    assert "frames" not in sweep.cell_settings(pend, "finetune", 0.0, 0)["env_kwargs"]
    two = dataclasses.replace(car, env_kwargs={"frames": 2})
    assert sweep.cell_settings(two, "finetune", 0.0, 0)["env_kwargs"] == {"frames": 2}


# -- the refit protocol (decoupled models: FrameAE) ----------------------------------------------
def tiny_frameae(**kw):
    base = dict(
        n_train=64, n_eval_data=32, epochs_base=1, epochs_finetune=2, batch_size=64,
        n_starts=1, eval_steps=3, n_pred=2, k_max=3,
        planner_kwargs={"horizon": 4, "num_samples": 8, "num_elites": 4, "iterations": 1},
    )  # fmt: skip
    base.update(kw)
    return make_config(preset="frameae", **base)


@pytest.fixture(scope="module")
def refit_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("refit")
    result = run_sweep(ENV, [0.0, 0.5], seeds=1, out=out, protocol="refit", config=tiny_frameae(),
                       workers=1, oracle=False, progress_bar=False)  # fmt: skip
    return out, result


def test_rescore_scores_the_saved_models_again_with_another_planner(refit_sweep, monkeypatch):
    out, _ = refit_sweep
    rows = sweep.rescore(out, planner="random", planner_kwargs={"horizon": 3}, progress_bar=False)
    assert [(r["beta"], r["seed"]) for r in rows] == [(0.0, 0), (0.5, 0)]
    assert all(len(r["time_in_goal_per_start"]) == 1 for r in rows)  # the sweep's one start
    cells = {r["beta"]: r["settings_hash"] for r in sweep.load_cells(out)}
    assert all(r["cell_settings_hash"] == cells[r["beta"]] for r in rows)
    (folder,) = (out / "rescored").iterdir()
    assert sorted(p.name for p in folder.iterdir()) == ["beta0.5_seed0.json", "beta0_seed0.json"]

    def no_scoring(*args, **kwargs):
        raise AssertionError("a cached result was scored again")

    monkeypatch.setattr(sweep, "control_scores", no_scoring)
    again = sweep.rescore(out, planner="random", planner_kwargs={"horizon": 3}, progress_bar=False)
    assert again == rows
    with pytest.raises(AssertionError, match="scored again"):  # other settings: scored afresh
        sweep.rescore(out, planner="random", planner_kwargs={"horizon": 2}, progress_bar=False)
    with pytest.raises(ValueError, match=r"cannot change \['n_train'\]"):
        sweep.rescore(out, n_train=10)
    with pytest.raises(ValueError, match="no finished cells"):
        sweep.rescore(out, betas=[0.7])
    with pytest.raises(FileNotFoundError, match="not a sweep folder"):
        sweep.rescore(out / "cells")


def test_frameae_preset_is_the_swingup_benchmark():
    p = make_config(preset="frameae")
    assert (p.env_id, p.env_kwargs, p.model) == (ENV, {"dt": 0.1}, "FrameAE")
    assert (p.planner, p.planner_kwargs["horizon"], p.objective) == ("icem", 20, "return")
    assert (p.eval_protocol, p.n_starts, p.eval_steps) == ("pendulum-swingup", 10, 50)
    assert (p.epochs_base, p.epochs_finetune, p.batch_size, p.lr) == (15, 60, 128, 1e-3)
    assert sweep.PRESET_PROTOCOLS["frameae"] == "refit" and "refit" in sweep.PROTOCOLS
    assert make_config(ENV, preset="frameae", n_train=3000).n_train == 3000
    with pytest.raises(ValueError, match="unknown"):
        make_config(preset="nope")
    with pytest.raises(ValueError, match="is for ccmbrl/PixelPendulum-v1"):
        make_config("ccmbrl/PixelCartPole-v1", preset="frameae")
    with pytest.raises(ValueError, match="objective"):
        make_config(ENV, objective="latent")


def test_paper_preset_trains_every_beta_jointly_with_the_encoder(tmp_path):
    import torch

    from ccmbrl.models import WorldModel

    p = make_config(preset="paper")
    assert (p.model, p.model_kwargs["architecture"], p.objective) == ("E2C", "frames", "quadratic")
    assert sweep.PRESET_PROTOCOLS["paper"] == "scratch"
    assert (p.planner, p.eval_protocol, p.epochs_base + p.epochs_finetune) == (
        "icem", "pendulum-swingup", 15,
    )  # fmt: skip
    cfg = make_config(
        preset="paper", n_train=64, n_eval_data=32, epochs_base=1, epochs_finetune=1,
        batch_size=32, n_starts=1, eval_steps=3, n_pred=2, k_max=3,
        planner_kwargs={"horizon": 4, "num_samples": 8, "num_elites": 4, "iterations": 1},
    )  # fmt: skip
    result = run_sweep(ENV, [0.0, 0.5], seeds=1, out=tmp_path, protocol="scratch", config=cfg,
                       workers=1, oracle=False, progress_bar=False)  # fmt: skip
    assert result["cells"] == 2
    enc = {}
    for beta in (0.0, 0.5):
        model = WorldModel.load(sweep.layout._model_path(tmp_path, 0, sweep.layout._tag(beta)))
        assert model.architecture == "frames" and model.transition_gradient == "stop"
        enc[beta] = torch.cat([q.flatten() for q in model.frames.encoder.parameters()])
    # same seed, same data and initialisation: only the regulariser moved the encoder apart
    assert not torch.allclose(enc[0.0], enc[0.5])


def test_a_target_makes_every_positive_beta_the_start_of_the_automatic_beta():
    from ccmbrl.experiment import _plugins
    from ccmbrl.sweep.cells import experiment_spec

    cfg = make_config(preset="paper", loss_kwargs={"target": -20.0, "beta_lr": 0.05})
    (auto,) = _plugins(experiment_spec(cfg, 0, 0.5))
    assert auto.auto and (auto.beta, auto.target, auto.beta_lr) == (0.5, -20.0, 0.05)
    (reference,) = _plugins(experiment_spec(cfg, 0, 0.0))
    assert not reference.auto and reference.beta == 0.0  # the fixed β = 0 it is paired with
    (fixed,) = _plugins(experiment_spec(make_config(preset="paper"), 0, 0.5))
    assert not fixed.auto and fixed.beta == 0.5


def test_a_new_setting_at_its_old_value_keeps_older_caches_valid():
    s = sweep.cell_settings(tiny_config(), "finetune", 0.5, 0)
    assert "objective" not in s  # results of sweeps before the setting existed still match
    assert sweep.cell_settings(tiny_frameae(), "refit", 0.5, 0)["objective"] == "return"


def test_refit_trains_one_base_and_refits_only_the_dynamics(refit_sweep):
    import torch

    from ccmbrl.models import WorldModel

    out, result = refit_sweep
    models = out / "models" / "seed0"
    assert (models / "base.pt").exists()
    base, m0, m5 = (WorldModel.load(models / f"{n}.pt") for n in ("base", "beta0", "beta0.5"))
    for name, p in base.state_dict().items():
        if not name.startswith("dynamics."):  # the encoder and decoder are frozen
            assert torch.equal(p, m0.state_dict()[name]) and torch.equal(p, m5.state_dict()[name])
    dyn = [n for n in base.state_dict() if n.startswith("dynamics.") and "weight" in n]
    assert any(not torch.equal(base.state_dict()[n], m0.state_dict()[n]) for n in dyn)
    assert any(not torch.equal(m0.state_dict()[n], m5.state_dict()[n]) for n in dyn)
    rows = {r["beta"]: r for r in result["rows"]}
    assert set(rows) == {0.0, 0.5}
    for r in rows.values():
        assert math.isfinite(r["time_in_goal"]) and math.isfinite(r["log_det_W"])
        assert len(r["time_in_goal_per_start"]) == 1
    assert sorted(p.name for p in (out / "runs").iterdir()) == [
        "base_seed0", "beta0.5_seed0", "beta0_seed0"]  # fmt: skip
    summary = (out / "summary.md").read_text()
    assert "(refit)" in summary and "Paired against β = 0 (time_in_goal" in summary


def test_refit_cells_are_cached_and_resume(refit_sweep, monkeypatch, capsys):
    out, result = refit_sweep
    row = json.loads((out / "cells" / "beta0.5_seed0.json").read_text())
    want = sweep.cell_settings(tiny_frameae(), "refit", 0.5, 0)
    assert row["settings"] == want and row["settings_hash"] == sweep.settings_hash(want)

    def boom(spec):
        raise AssertionError("recomputed")

    monkeypatch.setattr(sweep, "run_cell", boom)
    monkeypatch.setattr(sweep, "run_base", boom)
    again = run_sweep(ENV, [0.0, 0.5], seeds=1, out=out, protocol="refit", config=tiny_frameae(),
                      workers=1, oracle=False, progress_bar=False)  # fmt: skip
    assert again["reused"] == 2 and "2 of 2 cells reused" in capsys.readouterr().out
    with pytest.raises(CacheMismatchError, match=r"epochs_finetune: 2 → 3"):
        run_sweep(ENV, [0.0, 0.5], seeds=1, out=out, protocol="refit",
                  config=tiny_frameae(epochs_finetune=3), workers=1, oracle=False,
                  progress_bar=False)  # fmt: skip


def test_refit_refuses_a_model_without_a_dynamics_stage(tmp_path, monkeypatch):
    monkeypatch.setattr(sweep, "run_base", lambda spec: pytest.fail("must refuse before work"))
    with pytest.raises(ValueError, match="'dynamics' stage"):
        run_sweep(ENV, [0.0, 0.5], seeds=1, out=tmp_path, protocol="refit", config=tiny_config(),
                  workers=1, oracle=False, progress_bar=False)  # fmt: skip
    assert not (tmp_path / "cells").exists()


def test_refit_progress_counts_base_epochs_and_refit_epochs(tmp_path, monkeypatch):
    seen = _record_progress(monkeypatch)
    run_sweep(ENV, [0.0, 0.5], seeds=1, out=tmp_path, protocol="refit",
              config=tiny_frameae(epochs_base=2, epochs_finetune=1), workers=1, oracle=False,
              progress_bar=True, verbose=0)  # fmt: skip
    total = 2 + 2 * (1 + 1)  # autoencoder epochs, then (refit epochs + evaluation) per cell
    assert seen[0] == ["total", total] and sum(x for x in seen[1:]) == total


def test_return_objective_plans_on_the_reward_head(monkeypatch):
    import gymnasium as gym

    from ccmbrl import evaluation as ev
    from ccmbrl.planning import RewardObjective

    seen = {}
    real = ev.mpc_controller

    def spy(model, env, planner, protocol, **kw):
        seen["cost"] = kw.get("cost")
        return real(model, env, planner, protocol, **kw)

    monkeypatch.setattr(ev, "mpc_controller", spy)
    from ccmbrl.models import FrameAE

    env = gym.make(ENV, dt=0.1)
    model = FrameAE.for_env(env).eval()
    res = sweep.control_scores(tiny_frameae(), env, model)
    env.close()
    assert isinstance(seen["cost"], RewardObjective) and math.isfinite(res["return"])
