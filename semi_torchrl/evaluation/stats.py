"""Student-t confidence intervals, the seed-level t-test and its power, from ``scipy.stats``.

The plain "mean ± 95 % CI over tests" columns need one Student-t quantile per cell, the
seed-level test of Table 2's claims a t tail probability, and its sample size the noncentral t.
All three come from ``scipy.stats`` (``t.ppf``, ``t.sf``, ``nct``, ``norm.ppf``); what this
module adds is the project's conventions around them: the NaN semantics of small samples
(n < 2 gives a NaN half-width, n = 0 a NaN mean, documented in
:mod:`semi_torchrl.evaluation.metrics`, which re-exports the CI), the zero-SD case of the t-test
(p 0 for a non-zero mean, 1 for a zero one, where scipy would return NaN) and the G*Power-style
search for the fewest seeds.

Equal to the former hand-written implementation (incomplete beta by continued fraction,
inverted by bisection; the power as a trapezoid integral over the chi distribution of the
sample SD) within 1e-12 for the quantiles and p-values; the power differs by < 1e-6 where the
old integral was coarse (df = 2), < 1e-9 elsewhere, and now is exact (``scipy.stats.nct``).

The seed-level paired t-test of Table 2's claims (:func:`paired_t_test`, on one mean
difference per training seed) and its sample size (:func:`paired_t_power`,
:func:`seeds_for_power`) live here; their use on per-route rows is
:mod:`semi_torchrl.evaluation.seed_level`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = ["MetricSummary", "SeedTest", "mean_ci", "paired_t_power", "paired_t_test",
           "seeds_for_power", "t_cdf", "t_quantile"]


def _sps():  # noqa: ANN202
    """``scipy.stats``, imported on first use: it costs about 0.5 s, and every spawned worker
    imports this module through ``semi_torchrl.evaluation`` without needing it."""
    from scipy import stats

    return stats


def t_cdf(t: float, df: float) -> float:
    """Student-t CDF: ``scipy.special.stdtr``, the function ``scipy.stats.t.cdf`` evaluates,
    without importing ``scipy.stats`` (about 0.5 s of every evaluation report)."""
    from scipy import special

    return float(special.stdtr(df, t))


def t_quantile(p: float, df: float) -> float:
    """Student-t quantile (``scipy.stats.t.ppf``); ValueError outside 0 < p < 1, df > 0
    (scipy would return NaN silently)."""
    if not 0.0 < p < 1.0 or not df > 0:
        raise ValueError(f"need 0 < p < 1 and df > 0, got p={p}, df={df}")
    from scipy import special  # what scipy.stats.t.ppf evaluates (see t_cdf)

    return float(special.stdtrit(df, p))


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
        p = min(1.0, 2.0 * float(_sps().t.sf(abs(t), n - 1)))
    return SeedTest(n, max(n - 1, 0), mean, sd, t, p, ci.low, ci.high, confidence)


def normal_z(alpha: float, power: float) -> float:
    """z_{1−α/2} + z_power: the normal approximation's factor of a two-sided test's size."""
    return float(_sps().norm.ppf(1.0 - alpha / 2.0) + _sps().norm.ppf(power))


def paired_t_power(n: int, effect_size: float, alpha: float = 0.05) -> float:
    """Exact power of the two-sided level-``alpha`` paired (one-sample) t-test with ``n``
    pairs when the true mean difference is ``effect_size`` standard deviations (Cohen's d):
    P(|T'| > t_{1−α/2, n−1}), T' noncentral t with df n − 1 and noncentrality d√n
    (``scipy.stats.nct``)."""
    if n < 2 or not 0.0 < alpha < 1.0:
        raise ValueError(f"need n >= 2 and 0 < alpha < 1, got n={n}, alpha={alpha}")
    df, delta = n - 1, abs(effect_size) * math.sqrt(n)
    c = t_quantile(1.0 - alpha / 2.0, df)
    return float(np.clip(_sps().nct.sf(c, df, delta) + _sps().nct.cdf(-c, df, delta), 0.0, 1.0))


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
    z = normal_z(alpha, power)
    n = max(2, math.floor((z / d) ** 2))  # the z-test's size: a lower bound for the t-test's
    while n <= max_n and paired_t_power(n, d, alpha) < power:
        n += 1
    return n if n <= max_n else None
