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
