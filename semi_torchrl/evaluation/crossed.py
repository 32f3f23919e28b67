"""The crossed seed × route bootstrap of Table 2: the test grid, its resample weights, intervals.

A test is ``(town, route, seed)``: every seed drives the same routes, so seeds and routes are
*crossed*, and a seed's tests share one trained policy.  rliable's stratified bootstrap
(``rliable.library.StratifiedBootstrap``) resamples the runs of each task independently, which
treats a seed's tests in different towns as unrelated and cannot keep two methods' tests paired;
this module is the project's own answer (Owen 2007's "pigeonhole" bootstrap):

* each resample draws the S seeds with replacement and, independently in each town (a stratum),
  its R_t routes with replacement; the resampled set is every drawn route crossed with every
  drawn seed, so cell (town, route, seed) gets weight ``count(route) · count(seed)``;
* a statistic is a function of those weights (``Stat``: ``[B, cells] -> [B]``), so every
  method's numbers and their paired differences move together under one resample;
* 95 % percentile intervals, 10 000 resamples, ``numpy.random.default_rng(seed)``.

It takes the observed seeds as the population: with S = 3 it sees (S−1)/S of the seed variance,
so its intervals are if anything too narrow (the seed-level t-test of
:mod:`~semi_torchrl.evaluation.seed_level` is the cross-check).  Where a point statistic has an
rliable or scipy definition, :func:`bootstrap` takes that value as ``point`` and the weighted
statistic only for the resamples (:mod:`~semi_torchrl.evaluation.aggregates`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from semi_torchrl.evaluation.metrics import RouteResult

N_RESAMPLES = 10_000
Key = tuple[str, int, int]
Stat = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Grid:
    """The test design: towns (strata), each town's routes, the seeds; cells = their crossing."""

    towns: tuple[str, ...]
    routes: tuple[tuple[int, ...], ...]
    seeds: tuple[int, ...]

    @classmethod
    def of(cls, keys: Iterable[Key]) -> Grid:
        keys = set(keys)
        towns = tuple(sorted({k[0] for k in keys}))
        return cls(towns, tuple(tuple(sorted({k[1] for k in keys if k[0] == t})) for t in towns),
                   tuple(sorted({k[2] for k in keys})))

    @property
    def cells(self) -> list[Key]:
        return [(t, r, s) for t, rs in zip(self.towns, self.routes, strict=True)
                for r in rs for s in self.seeds]

    def town_of_cell(self) -> np.ndarray:
        return np.repeat(np.arange(len(self.towns)), [len(rs) * len(self.seeds) for rs in self.routes])


@lru_cache(maxsize=16)
def resample_weights(grid: Grid, n_resamples: int = N_RESAMPLES, seed: int = 0) -> np.ndarray:
    """``[B, cells]`` bootstrap weights: count(route drawn in its town) · count(seed drawn)."""
    rng, s = np.random.default_rng(seed), len(grid.seeds)
    cs = rng.multinomial(s, np.full(s, 1.0 / s), size=n_resamples)
    cr = np.concatenate([rng.multinomial(len(rs), np.full(len(rs), 1.0 / len(rs)), size=n_resamples)
                         for rs in grid.routes], axis=1)
    w = (cr[:, :, None] * cs[:, None, :]).reshape(n_resamples, -1).astype(np.float64)
    w.flags.writeable = False  # cached: shared by every statistic of the grid
    return w


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _column(by_key: Mapping[Key, RouteResult], grid: Grid, metric: str) -> np.ndarray:
    """``metric`` per cell, NaN where the test is absent, failed or lacks the metric."""
    vals = [None if (r := by_key.get(k)) is None or r.failed else getattr(r, metric)
            for k in grid.cells]
    return np.asarray([math.nan if v is None else float(v) for v in vals])


def mean_stat(v: np.ndarray) -> Stat:
    """Weighted plain mean over the finite cells (a ``[cells, T]`` ``v`` gives ``[B, T]``)."""
    ok = np.isfinite(v)
    return lambda w: _ratio(w @ np.where(ok, v, 0.0), w @ ok.astype(float))


def _interval(boot: np.ndarray, confidence: float) -> tuple[float, float, float]:
    boot, q = boot[np.isfinite(boot)], (1.0 - confidence) / 2.0
    lo, hi = np.quantile(boot, [q, 1.0 - q]) if boot.size else (math.nan, math.nan)
    return float(lo), float(hi), float(boot.std(ddof=1)) if boot.size > 1 else math.nan


def bootstrap(stat: Stat, grid: Grid, *, n_resamples: int = N_RESAMPLES, seed: int = 0,
              confidence: float = 0.95, point: float | None = None) -> dict[str, float]:
    """Point estimate, percentile CI and SE over ``resample_weights``.  The point is ``point``
    where given (a statistic computed by rliable or scipy on the observed tests), else
    ``stat`` at all weights 1 (the two agree where both exist: the tests pin it)."""
    lo, hi, se = _interval(stat(resample_weights(grid, n_resamples, seed)), confidence)
    value = float(stat(np.ones((1, len(grid.cells))))[0]) if point is None else float(point)
    return {"value": value, "low": lo, "high": hi, "se": se}


def bootstrap_curve(stat: Stat, grid: Grid, *, point: np.ndarray, n_resamples: int = N_RESAMPLES,
                    seed: int = 0, confidence: float = 0.95) -> dict[str, list[float]]:
    """:func:`bootstrap` of a curve: ``stat`` gives ``[B, T]``, one percentile band per point."""
    boot = stat(resample_weights(grid, n_resamples, seed))
    lo, hi, _ = zip(*(_interval(boot[:, j], confidence) for j in range(boot.shape[1])), strict=True)
    return {"value": [float(x) for x in point], "low": list(lo), "high": list(hi)}

