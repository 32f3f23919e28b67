"""Student-t confidence intervals for the evaluation tables, without scipy.

The plain "mean ± 95 % CI over tests" columns need one Student-t quantile per cell. That
is the only thing scipy would be used for in the whole package, so rather than adding a
heavy dependency (and a version pin) to the install, the quantile is computed here: the
t CDF through the regularised incomplete beta function (its continued fraction, modified
Lentz), inverted by bisection. Accurate to ~1e-12, checked against reference t quantiles
in tests/test_metrics.py; speed is irrelevant at a few hundred cells per report.

Re-exported by :mod:`semi_torchrl.evaluation.metrics`, where the CI semantics (n < 2 gives
a NaN half-width, n = 0 a NaN mean) are documented alongside the metrics.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

__all__ = ["MetricSummary", "mean_ci", "t_cdf", "t_quantile"]


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta (modified Lentz, Numerical Recipes 6.4)."""
    tiny, qab, qap, qam = 1e-300, a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        m2 = 2 * m
        for aa in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                   -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularised incomplete beta I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    lbt = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(lbt) * _betacf(a, b, x) / a
    return 1.0 - math.exp(lbt) * _betacf(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """Student-t CDF."""
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """Student-t quantile by bisection on ``t_cdf`` (accurate to ~1e-12)."""
    if not 0.0 < p < 1.0 or df <= 0:
        raise ValueError(f"need 0 < p < 1 and df > 0, got p={p}, df={df}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
        if hi - lo < 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


@dataclass
class MetricSummary:
    """Plain mean over tests with a Student-t CI; ``half_width`` NaN when n < 2."""

    mean: float
    half_width: float
    low: float
    high: float
    n: int


def mean_ci(values: Iterable[float], confidence: float = 0.95) -> MetricSummary:
    """Mean ± t_{(1+c)/2, n−1} · s / √n, s the sample std (ddof=1); NaN CI when n < 2."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    v = np.asarray([float(x) for x in values], dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError("mean_ci got non-finite values; exclude failed routes first")
    n = int(v.size)
    if n == 0:
        return MetricSummary(math.nan, math.nan, math.nan, math.nan, 0)
    mean = float(v.mean())
    if n == 1:
        return MetricSummary(mean, math.nan, math.nan, math.nan, 1)
    hw = t_quantile(0.5 + confidence / 2.0, n - 1) * float(v.std(ddof=1)) / math.sqrt(n)
    return MetricSummary(mean, hw, mean - hw, mean + hw, n)
