"""Statistics for the outcome table (paper Fig. 6): two-sided two-proportion z-tests,
Wilson score intervals, relative improvement and success time mean ± standard error.

Implemented with numpy and the standard library's normal distribution (``math.erfc``,
:class:`statistics.NormalDist`), so writing an evaluation's summary imports nothing heavy; the
tests check them against statsmodels' ``proportions_ztest`` (pooled variance) and
``proportion_confint(method="wilson")``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

SIGNIFICANCE: float = 0.05
"""p below this is marked in the outcome table (paper: p < 0.05)."""


@dataclass(frozen=True)
class ZTest:
    """Two-sided two-proportion z-test result: z statistic and p-value."""

    z: float
    p: float

    @property
    def significant(self) -> bool:
        return bool(np.isfinite(self.p) and self.p < SIGNIFICANCE)


def _check_counts(k: int, n: int, name: str) -> None:
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"{name}: need 0 <= k <= n, got k={k}, n={n}")


def two_proportion_ztest(k1: int, n1: int, k2: int, n2: int) -> ZTest:
    """Two-sided z-test of p1 = p2 with the pooled variance estimate.

    z = (k1/n1 − k2/n2) / sqrt(p̂ (1 − p̂) (1/n1 + 1/n2)), p̂ = (k1 + k2) / (n1 + n2);
    p = 2 (1 − Φ(|z|)). Identical to ``statsmodels.stats.proportion.proportions_ztest``
    with its defaults. When both samples are all-success or all-failure (p̂ ∈ {0, 1}) the
    proportions are identical and the result is z = 0, p = 1 (statsmodels returns NaN).
    """
    _check_counts(k1, n1, "sample 1")
    _check_counts(k2, n2, "sample 2")
    if n1 == 0 or n2 == 0:
        return ZTest(float("nan"), float("nan"))
    pooled = (k1 + k2) / (n1 + n2)
    var = pooled * (1.0 - pooled) * (1.0 / n1 + 1.0 / n2)
    diff = k1 / n1 - k2 / n2
    if var <= 0.0:
        return ZTest(0.0, 1.0)
    z = diff / math.sqrt(var)
    return ZTest(float(z), math.erfc(abs(z) / math.sqrt(2.0)))   # 2 (1 − Φ(|z|))


def wilson_interval(k: int, n: int, alpha: float = SIGNIFICANCE) -> tuple[float, float]:
    """Wilson score interval of a proportion k/n at confidence 1 − alpha.

    (p̂ + z²/2n ± z sqrt(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n), z = Φ⁻¹(1 − alpha/2).
    Returns (nan, nan) for n = 0.
    """
    _check_counts(k, n, "proportion")
    if n == 0:
        return (float("nan"), float("nan"))
    z = NormalDist().inv_cdf(1.0 - alpha / 2.0)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if k == 0 else max(0.0, centre - half)   # exact ends: the formula cancels to 0 / 1
    hi = 1.0 if k == n else min(1.0, centre + half)    # there only up to rounding
    return (lo, hi)


def relative_improvement(p: float, p_reference: float) -> float:
    """(p − p_ref) / p_ref: the paper's "80 % relative improvement" is 0.8.

    Returns +inf when p_ref = 0 < p, NaN when both are 0.
    """
    if p_reference == 0:
        return float("nan") if p == 0 else float("inf")
    return (p - p_reference) / p_reference


def mean_sem(values) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std, ddof = 1, over sqrt(n)).

    Empty input gives (nan, nan); one value gives (value, nan). Matches ``scipy.stats.sem``.
    """
    v = np.asarray([x for x in values if x is not None], dtype=np.float64)
    if v.size == 0:
        return (float("nan"), float("nan"))
    if v.size == 1:
        return (float(v[0]), float("nan"))
    return (float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)))
