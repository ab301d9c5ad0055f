"""avr.stats against scipy.stats and hand-computed values."""

import numpy as np
import pytest
from scipy import stats as sps

from avr.stats import compare, mcnemar, paired_diff


def test_mcnemar_hand_computed():
    # a right / b wrong on 1 test, a wrong / b right on 5, 4 ties:
    # p = 2 * P[Binom(6, 1/2) <= 1] = 2 * (1 + 6) / 64.
    a = np.array([1, 0, 0, 0, 0, 0, 1, 1, 0, 0], bool)
    b = np.array([0, 1, 1, 1, 1, 1, 1, 1, 0, 0], bool)
    r = mcnemar(a, b)
    assert (r["a_only"], r["b_only"], r["n"]) == (1, 5, 10)
    assert r["p_value"] == pytest.approx(14 / 64, abs=1e-12)
    assert r["diff"] == pytest.approx(0.3 - 0.7)


def test_mcnemar_matches_scipy_binomtest():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.random(200) < 0.7
        b = rng.random(200) < rng.uniform(0.5, 0.9)
        r = mcnemar(a, b)
        k, n = r["a_only"], r["a_only"] + r["b_only"]
        ref = sps.binomtest(k, n, 0.5).pvalue if n else 1.0
        assert r["p_value"] == pytest.approx(ref, rel=1e-9)


def test_mcnemar_no_discordant_and_bad_input():
    x = np.array([1, 0, 1], bool)
    assert mcnemar(x, x)["p_value"] == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar(x, x[:2])
    with pytest.raises(ValueError, match="0/1"):
        mcnemar(np.array([0, 2, 1]), x)


def test_paired_diff_matches_scipy_ttest_rel():
    rng = np.random.default_rng(0)
    a = rng.normal(2.0, 1.0, 300)
    b = a + rng.normal(-0.3, 0.5, 300)
    r = paired_diff(a, b, ci=0.95)
    d = a - b
    assert r["mean_diff"] == pytest.approx(d.mean())
    assert r["p_value"] == pytest.approx(sps.ttest_rel(a, b).pvalue, rel=1e-9)
    lo, hi = sps.t.interval(0.95, d.size - 1, loc=d.mean(), scale=sps.sem(d))
    assert (r["t_lo"], r["t_hi"]) == (pytest.approx(lo), pytest.approx(hi))
    # Percentile bootstrap of the mean of 300 near-normal values: close to the t interval
    # (half-width ~0.06; 0.01 is a few Monte Carlo errors of a 10,000-draw quantile).
    assert r["boot_lo"] == pytest.approx(lo, abs=0.01)
    assert r["boot_hi"] == pytest.approx(hi, abs=0.01)


def test_paired_diff_constant_difference_and_compare():
    a = np.array([3.0, 4.0, 5.0])
    r = paired_diff(a, a - 1.0)
    assert (r["mean_diff"], r["t_lo"], r["t_hi"], r["boot_lo"], r["boot_hi"]) == (1.0, 1.0, 1.0, 1.0, 1.0)
    c = compare({"success": [1, 0, 1], "obs": a}, {"success": [1, 1, 1], "obs": a - 1.0},
                continuous=["obs"])
    assert c["success"]["b_only"] == 1 and c["obs"]["mean_diff"] == 1.0
    with pytest.raises(KeyError, match="travel"):
        compare({"success": [1]}, {"success": [1]}, continuous=["travel"])
