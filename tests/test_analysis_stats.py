"""z-tests, Wilson intervals and mean ± sem against statsmodels / scipy values."""

import math

import numpy as np
import pytest
from scipy import stats as st
from statsmodels.stats.proportion import proportion_confint, proportions_ztest

from forcediff.analysis.stats import mean_sem, relative_improvement, two_proportion_ztest, wilson_interval

CASES = [(10, 40, 18, 40), (18, 40, 10, 40), (0, 40, 5, 40), (39, 40, 30, 40), (3, 7, 12, 13),
         (20, 40, 20, 40), (1, 2, 0, 3)]


@pytest.mark.parametrize("k1,n1,k2,n2", CASES)
def test_ztest_matches_statsmodels_pooled_two_sided(k1, n1, k2, n2):
    z_ref, p_ref = proportions_ztest([k1, k2], [n1, n2])
    r = two_proportion_ztest(k1, n1, k2, n2)
    if np.isnan(z_ref):   # 0/0: identical proportions
        assert (r.z, r.p) == (0.0, 1.0)
    else:
        assert r.z == pytest.approx(z_ref, rel=1e-10, abs=1e-12)
        assert r.p == pytest.approx(p_ref, rel=1e-10, abs=1e-12)


def test_ztest_degenerate_cases():
    assert two_proportion_ztest(0, 40, 0, 40).p == 1.0
    assert two_proportion_ztest(40, 40, 40, 40).p == 1.0
    assert math.isnan(two_proportion_ztest(0, 0, 3, 5).p)
    with pytest.raises(ValueError, match="sample 1"):
        two_proportion_ztest(5, 4, 1, 4)


def test_ztest_significance_at_paper_scale():
    # 10/40 vs 18/40 is not significant; 5/40 vs 18/40 is (statsmodels p = 0.0017)
    assert not two_proportion_ztest(10, 40, 18, 40).significant
    assert two_proportion_ztest(5, 40, 18, 40).significant


@pytest.mark.parametrize("k,n", [(0, 40), (1, 40), (18, 40), (40, 40), (3, 7), (0, 1)])
@pytest.mark.parametrize("alpha", [0.05, 0.1])
def test_wilson_matches_statsmodels(k, n, alpha):
    lo_ref, hi_ref = proportion_confint(k, n, alpha=alpha, method="wilson")
    lo, hi = wilson_interval(k, n, alpha)
    assert lo == pytest.approx(lo_ref, abs=1e-12) and hi == pytest.approx(hi_ref, abs=1e-12)


def test_wilson_interval_ends_exactly_at_0_and_1():
    """No/all successes bound the interval at exactly 0 / 1 (the formula reaches them only up
    to rounding, and a bar's error below 0 is an error for matplotlib)."""
    for n in (2, 7, 40, 64, 1000):
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0
        assert 0.0 < wilson_interval(1, n)[0] and wilson_interval(n - 1, n)[1] < 1.0


def test_relative_improvement_paper_headline():
    assert relative_improvement(18 / 40, 10 / 40) == pytest.approx(0.8)   # "80 % improvement"
    assert relative_improvement(0.2, 0.0) == math.inf
    assert math.isnan(relative_improvement(0.0, 0.0))


def test_mean_sem_matches_scipy():
    x = [31.2, 45.0, 52.5, 60.1, 38.8]
    m, s = mean_sem(x)
    assert m == pytest.approx(np.mean(x)) and s == pytest.approx(st.sem(x))
    assert mean_sem([7.0]) [0] == 7.0 and math.isnan(mean_sem([7.0])[1])
    assert all(math.isnan(v) for v in mean_sem([]))
    assert mean_sem([1.0, None, 3.0]) == pytest.approx((2.0, st.sem([1.0, 3.0])))
