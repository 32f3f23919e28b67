"""Student-t confidence intervals for the evaluation tables, without scipy.

The plain "mean ± 95 % CI over tests" columns need one Student-t quantile per cell. That
is the only thing scipy would be used for in the whole package, so rather than adding a
heavy dependency (and a version pin) to the install, the quantile is computed here: the
t CDF through the regularised incomplete beta function (its continued fraction, modified
Lentz), inverted by bisection. Accurate to ~1e-12, checked against reference t quantiles
in tests/test_metrics.py; speed is irrelevant at a few hundred cells per report.

Re-exported by :mod:`semi_torchrl.evaluation.metrics`, where the CI semantics (n < 2 gives
a NaN half-width, n = 0 a NaN mean) are documented alongside the metrics.

The seed-level paired t-test of Table 2's claims (:func:`paired_t_test`, on one mean
difference per training seed) and its sample size (:func:`paired_t_power`, the exact power
through the noncentral t, and :func:`seeds_for_power`) live here too, for the same reason;
their use on per-route rows is :mod:`semi_torchrl.evaluation.seed_level`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

__all__ = ["MetricSummary", "SeedTest", "mean_ci", "paired_t_power", "paired_t_test",
           "seeds_for_power", "t_cdf", "t_quantile"]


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


@dataclass
class SeedTest:
    """A two-sided one-sample t-test of per-seed mean differences (df = n_seeds − 1) and the
    t interval of their mean; t, p and the interval are NaN when n_seeds < 2."""

    n_seeds: int
    df: int
    mean: float
    sd: float
    t: float
    p: float
    low: float
    high: float
    confidence: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def paired_t_test(diffs: Iterable[float], confidence: float = 0.95) -> SeedTest:
    """The t-test of H0 "mean of ``diffs`` = 0" (``diffs``: one paired difference per seed).

    t = mean / (sd / √n), sd with ddof=1, p = 2 · P(T_{n−1} > |t|); when every difference is
    the same (sd = 0) p is 0 for a non-zero mean and 1 for a zero one."""
    d = [float(x) for x in diffs]
    if not all(math.isfinite(x) for x in d):
        raise ValueError(f"paired_t_test got non-finite differences {d}; drop missing seeds first")
    ci, n = mean_ci(d, confidence), len(d)
    mean = sum(d) / n if n else math.nan
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1)) if n > 1 else math.nan
    if n < 2:
        t = p = math.nan
    elif sd == 0:
        t, p = (math.copysign(math.inf, mean), 0.0) if mean else (0.0, 1.0)
    else:
        t = mean / (sd / math.sqrt(n))
        p = min(1.0, 2.0 * t_cdf(-abs(t), n - 1))
    return SeedTest(n, max(n - 1, 0), mean, sd, t, p, ci.low, ci.high, confidence)


def _normal_cdf(x: np.ndarray) -> np.ndarray:
    return np.vectorize(NormalDist().cdf, otypes=[float])(x)


def paired_t_power(n: int, effect_size: float, alpha: float = 0.05, grid: int = 4001) -> float:
    """Exact power of the two-sided level-``alpha`` paired (one-sample) t-test with ``n``
    pairs when the true mean difference is ``effect_size`` standard deviations (Cohen's d).

    P(|T'| > t_{1−α/2, n−1}), T' noncentral t (df n − 1, noncentrality d√n), integrated over
    the chi distribution of the sample SD (trapezoid on ``grid`` points)."""
    if n < 2 or not 0.0 < alpha < 1.0:
        raise ValueError(f"need n >= 2 and 0 < alpha < 1, got n={n}, alpha={alpha}")
    df, delta = n - 1, abs(effect_size) * math.sqrt(n)
    c = t_quantile(1.0 - alpha / 2.0, df)
    # u ~ chi_df: density 2 u^(df-1) exp(-u²/2) / (2^(df/2) Γ(df/2)); T' = (Z + δ) / (u / √df)
    u = np.linspace(max(0.0, math.sqrt(df) - 12.0), math.sqrt(df) + 12.0, grid)
    logf = (math.log(2.0) + (df - 1) * np.log(np.maximum(u, 1e-300)) - u * u / 2.0
            - (df / 2.0) * math.log(2.0) - math.lgamma(df / 2.0))
    f, s = np.exp(logf), u / math.sqrt(df)
    reject = 1.0 - _normal_cdf(c * s - delta) + _normal_cdf(-c * s - delta)
    return float(np.clip(np.trapezoid(f * reject, u), 0.0, 1.0))


def seeds_for_power(effect: float, sd: float, alpha: float = 0.05, power: float = 0.8,
                    max_n: int = 100_000) -> int | None:
    """Fewest pairs (seeds) for which the two-sided paired t-test at level ``alpha`` detects a
    mean difference ``effect`` with ``power``, the SD of a pair's difference being ``sd``
    (G*Power's "matched pairs" sample size). None: not reachable within ``max_n``."""
    if not (sd > 0 and math.isfinite(sd) and math.isfinite(effect)) or effect == 0:
        raise ValueError(f"need a finite effect != 0 and a finite sd > 0, got effect={effect}, sd={sd}")
    if not 0.0 < power < 1.0:
        raise ValueError(f"power must be in (0, 1), got {power}")
    d = abs(effect) / sd
    z = NormalDist().inv_cdf(1.0 - alpha / 2.0) + NormalDist().inv_cdf(power)
    n = max(2, math.floor((z / d) ** 2))  # the z-test's size: a lower bound for the t-test's
    while n <= max_n and paired_t_power(n, d, alpha) < power:
        n += 1
    return n if n <= max_n else None
