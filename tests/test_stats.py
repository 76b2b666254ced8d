"""ccmbrl.stats: IQM, bootstrap intervals and probability of improvement (rliable's tools)."""

import math

import numpy as np
import pytest

from ccmbrl.stats import (
    bootstrap_paired,
    improvement_per_row,
    iqm,
    iqm_ci,
    iqm_per_row,
    probability_of_improvement,
)


def test_iqm_is_scipys_trim_mean_at_a_quarter():
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5  # mean of 3..6
    assert iqm([1.0, 2.0, 30.0]) == 11.0  # n < 4: nothing is cut
    assert iqm([5.0, math.nan, 7.0]) == 6.0  # non-finite values dropped
    assert math.isnan(iqm([]))
    assert np.allclose(iqm(np.arange(16.0).reshape(2, 8), axis=1), [3.5, 11.5])
    # robust: one wild episode hardly moves it
    assert iqm([10, 11, 12, 13, 1e6, 9, 10, 11]) == pytest.approx(
        iqm([10, 11, 12, 13, 9, 10, 11]), rel=0.1
    )


def test_iqm_ci_brackets_the_estimate_and_needs_two_samples():
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 1.0, size=40)
    m, lo, hi = iqm_ci(x)
    assert lo < m < hi and lo < 5.0 < hi and hi - lo < 1.5
    assert iqm_ci(x, seed=1) != (m, lo, hi) and iqm_ci(x) == (m, lo, hi)  # seeded
    m1, lo1, hi1 = iqm_ci([3.0])
    assert m1 == 3.0 and math.isnan(lo1) and math.isnan(hi1)


def test_probability_of_improvement_counts_ties_half():
    assert probability_of_improvement([1, 2, 3], [2, 2, 2]) == pytest.approx(0.5)
    assert probability_of_improvement([1, 1], [2, 2]) == 1.0
    assert math.isnan(probability_of_improvement([math.nan], [1.0]))


def test_bootstrap_paired_keeps_pairs():
    rng = np.random.default_rng(0)
    ref = rng.uniform(10, 20, size=(3, 5))
    cost = 0.9 * ref  # every episode 10 % cheaper than its twin

    def stat(d):  # vectorised over resamples (first axis)
        rel = 100 * (iqm_per_row(d["c"]) / iqm_per_row(d["r"]) - 1)
        return {"rel": rel, "p": improvement_per_row(d["c"], d["r"])}

    out = bootstrap_paired({"c": cost, "r": ref}, stat)
    est, lo, hi = out["rel"]
    assert est == pytest.approx(-10.0) and lo == pytest.approx(-10.0) and hi == pytest.approx(-10.0)
    assert out["p"] == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="same seeds and start states"):
        bootstrap_paired({"c": cost, "r": ref[:, :4]}, stat)
    single = bootstrap_paired({"c": cost[:1, :1], "r": ref[:1, :1]}, stat)
    assert math.isnan(single["rel"][1])


def test_one_seed_resamples_start_states_and_pairs_them():
    ref = np.array([[10.0, 20.0, 30.0, 40.0]])
    cost = ref - np.array([[1.0, -1.0, 2.0, 3.0]])  # 3 of 4 episodes cheaper than their twin
    out = bootstrap_paired(
        {"c": cost, "r": ref}, lambda d: {"p": improvement_per_row(d["c"], d["r"])}, reps=500
    )
    est, lo, hi = out["p"]
    assert est == 0.75 and 0.0 <= lo < est < hi <= 1.0
    assert probability_of_improvement(cost, ref) == est


def _paired_rows(shifts, seeds=6, starts=8, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    rows = []
    for s in range(seeds):
        base = rng.uniform(0.0, 0.6, starts)
        for beta, shift in shifts.items():
            x = base + shift + rng.normal(0.0, 0.005, starts) * (beta != 0.0)
            rows.append({"beta": beta, "seed": s, "time_in_goal": float(x.mean()),
                         "time_in_goal_per_start": list(x), "log_det_W": -20.0 + 1e4 * beta,
                         "log_min_eig_W": -10.0 + 5e3 * beta})  # fmt: skip
    return rows


def test_paired_summary_gives_verdicts_from_the_paired_interval():
    from ccmbrl.report import paired_summary, paired_table

    rows = _paired_rows({0.0: 0.0, 1e-4: -0.1, 1e-3: 0.0, 1e-2: 0.1})
    s = {e["beta"]: e for e in paired_summary(rows, "time_in_goal")}
    assert s[0.0]["verdict"] == "reference" and s[0.0]["n"] == 6 and s[0.0]["episodes"] == 48
    hurt, none, helps = s[1e-4], s[1e-3], s[1e-2]
    assert hurt["verdict"] == "hurts" and hurt["mean_diff_hi"] < 0
    assert hurt["mean_diff"] == pytest.approx(-0.1, abs=0.01)
    assert hurt["seeds_worse"] == 6 and hurt["p_improve"] == 0.0
    assert none["verdict"] == "cannot tell" and none["mean_diff_lo"] < 0 < none["mean_diff_hi"]
    assert helps["verdict"] == "helps" and helps["p_improve"] == 1.0
    assert helps["log_min_eig_W_diff"] == pytest.approx(50.0)  # paired per-model change
    assert len(helps["seed_diffs"]) == 6
    table = paired_table(list(s.values()), "time in goal")
    assert "**hurts**" in table and "**helps**" in table and "**cannot tell**" in table


def test_paired_summary_of_a_cost_reports_raw_differences_and_lower_is_better():
    from ccmbrl.report import paired_summary

    rows = _paired_rows({0.0: 0.0, 0.5: -0.1})
    for r in rows:  # the same numbers read as a cost: lower is better
        r["mpc_cost_per_start"] = r.pop("time_in_goal_per_start")
    e = paired_summary(rows, "mpc_cost", higher_is_better=False)[1]
    assert e["mean_diff"] == pytest.approx(-0.1, abs=0.01) and e["mean_diff_hi"] < 0
    assert e["verdict"] == "helps" and e["p_improve"] == 1.0 and e["seeds_better"] == 6


def test_paired_summary_pairs_only_seeds_that_have_the_reference():
    from ccmbrl.report import paired_summary

    rows = _paired_rows({0.0: 0.0, 1e-4: -0.1}, seeds=3)
    rows = [r for r in rows if not (r["beta"] == 0.0 and r["seed"] == 2)]
    e = paired_summary(rows)[1]
    assert e["n"] == 2 and e["seeds"] == [0, 1]
