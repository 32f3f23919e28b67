"""Paired statistics for Table 2: SEMI − every other method on the same tests (bootstrap CIs,
rliable-style aggregates, the design's power); the compared rows come from ``METHODS``.

Why: the Totals of Table 2 are one number per method, decided by one or two crashes, and the
Student-t columns (:mod:`~semi_torchrl.evaluation.stats`) treat tests as independent, which
they are not: a seed's tests share one trained policy, and every seed drives the same routes.

* **Pairing**: a test is ``(town, route, seed)``; two methods are compared only on exactly
  the same tests (``pair`` raises, naming what is missing).  A test failed (or lacking the
  metric) in either method leaves that metric's paired difference (``n_dropped``).
* **Bootstrap** (two-level, stratified, crossed; Owen 2007's "pigeonhole" bootstrap): each
  resample draws the S seeds with replacement and, independently in each town, its R_t routes
  with replacement; the resampled set is every drawn route crossed with every drawn seed, so
  cell (town, route, seed) gets weight ``count(route) · count(seed)`` and keeps its paired
  difference.  Towns are strata.  All statistics use the same weights (SEMI's and the
  baseline's numbers move together); 95 % percentile intervals, 10 000 resamples,
  ``numpy.random.default_rng(seed)``.  It takes the observed seeds as the population: with
  S = 3 it sees (S−1)/S of the seed variance, so its intervals are if anything too narrow
  (the analytic SE of the power section is the cross-check).
* **Totals** (Table 2's "Total" rows) as :mod:`~semi_torchrl.evaluation.metrics` defines them.
* **rliable aggregates** (Agarwal et al. 2021), our implementation: IQM = mean of the middle
  50 % of a method's test scores, ``scipy.stats.trim_mean(x, 0.25)``'s convention (drop ``int(0.25 n)`` per end); probability of improvement P(SEMI better than Y)
  = per task (town) the Mann–Whitney U / (n m) over the two methods' tests, ties ½, averaged
  over towns (lower collision rate is better); unlike rliable both are resampled together.
* **Power**: a two-sided normal-approximation test of the mean paired difference, its variance
  from crossed random effects ``d = town mean + route(town) + seed + residual`` (ANOVA method
  of moments on the complete routes × seeds table): ``Var(mean) = σ_route²/R + σ_seed²/S +
  σ_res²/(R S)``; σ_seed² / total is the intra-seed correlation, Var / iid variance the design
  effect.  With 3 seeds σ_seed² has 2 df (relative SE √(2/df) = 100 %), so the sizes are rough
  and reported with their df and with σ_seed² = 0 as the other end.  The Total's MDE uses the
  bootstrap SE of SEMI − SW, scaled to other designs by the same model (an assumption).
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from statistics import NormalDist
from typing import Any

import numpy as np

from semi_torchrl.evaluation.driving_score import score_routes
from semi_torchrl.evaluation.metrics import HIGHER_IS_BETTER, WEIGHTED_METRICS, RouteResult
from semi_torchrl.methods import METHODS

BASELINE = "semi"
PAIRED_METRICS = ("collision_rate", "driving_score", "timesteps")
HEADLINE_METRICS = ("collision_rate", "similarity", "avg_speed_kmh", "timesteps", "driving_score")
N_RESAMPLES = 10_000
PAPER_EFFECT = -0.45  # the paper's SEMI vs SW Total collision rate: 0.33 vs 0.59
SEED_OPTIONS = (3, 5, 10, 20)
Key = tuple[str, int, int]
Stat = Callable[[np.ndarray], np.ndarray]


def compared_methods(baseline: str = BASELINE) -> tuple[str, ...]:
    """Every registered method but ``baseline`` (``register_method`` reaches the statistics)."""
    return tuple(m for m in METHODS if m != baseline)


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
    """Weighted plain mean over the finite cells."""
    ok = np.isfinite(v)
    return lambda w: _ratio(w @ np.where(ok, v, 0.0), w @ ok.astype(float))


def total_stat(by_key: Mapping[Key, RouteResult], grid: Grid, metric: str) -> Stat:
    """Table 2's Total of one method (survival-weighted or plain, as metrics.py defines it)."""
    v = _column(by_key, grid, metric)
    if metric not in WEIGHTED_METRICS:
        return mean_stat(v)
    ts = np.nan_to_num(_column(by_key, grid, "timesteps")) * np.isfinite(v)
    x, plain = np.nan_to_num(v) * ts, mean_stat(v)
    # no surviving frame at all: uniform weights, as metrics.py
    return lambda w: np.where((den := w @ ts) > 0, _ratio(w @ x, den), plain(w))


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean, ``scipy.stats.trim_mean(values, 0.25)``: drop int(n/4) per end."""
    x, k = np.sort(np.asarray(values, dtype=np.float64)), int(0.25 * len(values))
    return float(x[k:x.size - k].mean()) if x.size else math.nan


def iqm_stat(v: np.ndarray) -> Stat:
    """IQM of the weighted multiset (integer weights = repeats), vectorised over resamples."""
    ok = np.flatnonzero(np.isfinite(v))
    xs = v[idx := ok[np.argsort(v[ok], kind="stable")]]

    def stat(w: np.ndarray) -> np.ndarray:
        hi = np.cumsum(c := w[:, idx], axis=1)
        n = hi[:, -1:] if hi.shape[1] else np.zeros((len(w), 1))
        k = np.floor(0.25 * n)
        keep = np.clip(np.minimum(hi, n - k) - np.maximum(hi - c, k), 0.0, None)
        return _ratio(keep @ xs, keep.sum(axis=1))

    return stat


def _beats(x: np.ndarray, y: np.ndarray, higher_is_better: bool) -> np.ndarray:
    better = x[:, None] > y[None, :] if higher_is_better else x[:, None] < y[None, :]
    return better + 0.5 * (x[:, None] == y[None, :])


def probability_of_improvement(x_by_task: Mapping[str, Sequence[float]],
                               y_by_task: Mapping[str, Sequence[float]],
                               higher_is_better: bool = True) -> float:
    """rliable's P(X > Y): per task U/(n m) (ties ½), averaged over the tasks X and Y share."""
    tasks = sorted(set(x_by_task) & set(y_by_task))
    ps = [_beats(np.asarray(x_by_task[t], float), np.asarray(y_by_task[t], float),
                 higher_is_better).mean() for t in tasks if len(x_by_task[t]) and len(y_by_task[t])]
    return float(np.mean(ps)) if ps else math.nan


def poi_stat(grid: Grid, vx: np.ndarray, vy: np.ndarray, higher_is_better: bool) -> Stat:
    """P(X better than Y) per town on the weighted tests, averaged over towns."""
    parts = []
    for t in range(len(grid.towns)):
        idx = np.flatnonzero(grid.town_of_cell() == t)
        mx, my = np.isfinite(x := vx[idx]), np.isfinite(y := vy[idx])
        m = np.where(mx[:, None] & my[None, :], _beats(np.nan_to_num(x), np.nan_to_num(y),
                                                        higher_is_better), 0.0)
        parts.append((idx, m, mx.astype(float), my.astype(float)))

    def stat(w: np.ndarray) -> np.ndarray:
        ps = [_ratio(((w[:, i] @ m) * w[:, i]).sum(axis=1), (w[:, i] @ mx) * (w[:, i] @ my))
              for i, m, mx, my in parts]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a resample with no valid town
            return np.nanmean(np.stack(ps), axis=0)

    return stat


def bootstrap(stat: Stat, grid: Grid, *, n_resamples: int = N_RESAMPLES, seed: int = 0,
              confidence: float = 0.95) -> dict[str, float]:
    """Point estimate (all weights 1), percentile CI and SE over ``resample_weights``."""
    boot = stat(resample_weights(grid, n_resamples, seed))
    boot, q = boot[np.isfinite(boot)], (1.0 - confidence) / 2.0
    lo, hi = np.quantile(boot, [q, 1.0 - q]) if boot.size else (math.nan, math.nan)
    return {"value": float(stat(np.ones((1, len(grid.cells))))[0]), "low": float(lo),
            "high": float(hi), "se": float(boot.std(ddof=1)) if boot.size > 1 else math.nan}


def pair(results: Sequence[RouteResult], a: str, b: str) -> tuple[Grid, dict, dict]:
    """The common grid and ``{key: result}`` of methods ``a`` and ``b``; raises ValueError
    naming the tests one of them lacks (a paired difference needs the same tests)."""
    by = {m: {r.key[:3]: r for r in results if r.method == m} for m in (a, b)}
    if missing := [m for m in (a, b) if not by[m]]:
        raise ValueError(f"no results for method(s) {missing}")
    only_a, only_b = sorted(set(by[a]) - set(by[b])), sorted(set(by[b]) - set(by[a]))
    if only_a or only_b:
        raise ValueError(f"{a} and {b} were not run on the same (town, route, seed) tests: "
                         f"missing from {b}: {only_a or 'none'}; missing from {a}: {only_b or 'none'}")
    return Grid.of(by[a]), by[a], by[b]


# ---------------------------------------------------------------- power


@dataclass
class VarianceComponents:
    """Crossed random effects of a paired difference (module docstring); variances ≥ 0."""

    mean: float
    route: float
    seed: float
    residual: float
    df_route: int
    df_seed: int
    df_residual: int
    n_routes: int  # all towns together
    n_seeds: int
    n_towns: int

    def variance_of_mean(self, n_routes: int | None = None, n_seeds: int | None = None) -> float:
        r, s = n_routes or self.n_routes, n_seeds or self.n_seeds
        return self.route / r + self.seed / s + self.residual / (r * s)

    def design_effect(self) -> float:
        iid = (self.route + self.seed + self.residual) / (self.n_routes * self.n_seeds)
        return self.variance_of_mean() / iid if iid > 0 else math.nan

    def to_dict(self) -> dict[str, Any]:
        total = (self.route + self.seed + self.residual) or math.nan
        return dict(vars(self)) | {"icc_seed": self.seed / total, "icc_route": self.route / total,
                                   "design_effect": self.design_effect(),
                                   "se_mean": math.sqrt(self.variance_of_mean())}


def variance_components(grid: Grid, d: np.ndarray) -> VarianceComponents:
    """ANOVA estimates on the routes whose every seed has a finite difference ``d`` (cells)."""
    s = len(grid.seeds)
    table = d.reshape(-1, s)
    town = np.repeat(np.arange(len(grid.towns)), [len(rs) for rs in grid.routes])
    keep = np.isfinite(table).all(axis=1)
    table, town = table[keep], town[keep]
    r, t = table.shape[0], len(np.unique(town))
    if s < 2 or r - t < 1:
        raise ValueError(f"variance components need >= 2 seeds and more routes than towns "
                         f"(complete routes {r}, towns {t}, seeds {s})")
    m_r, m_s, g = table.mean(axis=1), table.mean(axis=0), table.mean()
    town_mean = np.array([m_r[town == i].mean() for i in town])
    ms_route = s * float(((m_r - town_mean) ** 2).sum()) / (r - t)
    ms_seed = r * float(((m_s - g) ** 2).sum()) / (s - 1)
    ms_res = float(((table - m_r[:, None] - m_s[None, :] + g) ** 2).sum()) / ((r - 1) * (s - 1))
    return VarianceComponents(
        mean=float(g), route=max(0.0, (ms_route - ms_res) / s), seed=max(0.0, (ms_seed - ms_res) / r),
        residual=ms_res, df_route=r - t, df_seed=s - 1, df_residual=(r - 1) * (s - 1),
        n_routes=r, n_seeds=s, n_towns=t)


def _z(alpha: float, power: float) -> float:
    return NormalDist().inv_cdf(1.0 - alpha / 2.0) + NormalDist().inv_cdf(power)


def minimum_detectable_effect(vc: VarianceComponents, n_routes: int | None = None,
                              n_seeds: int | None = None, alpha: float = 0.05,
                              power: float = 0.8) -> float:
    """|effect| a two-sided level-α z-test detects with ``power``: (z_{1−α/2} + z_power)·SE."""
    return _z(alpha, power) * math.sqrt(vc.variance_of_mean(n_routes, n_seeds))


def _routes_per_town(vc: VarianceComponents, budget_var: float, s: int) -> int | None:
    """Fewest routes per town with Var(mean) ≤ budget_var at ``s`` seeds (None: unreachable)."""
    left, per_route = budget_var - vc.seed / s, vc.route + vc.residual / s
    if left <= 0:
        return None
    return max(1, math.ceil(per_route / left / vc.n_towns - 1e-9)) if per_route > 0 else 1


def required_seeds_routes(vc: VarianceComponents, effect: float, *, scale: float = 1.0,
                          seeds: Sequence[int] = SEED_OPTIONS, alpha: float = 0.05,
                          power: float = 0.8, max_seeds: int = 1000) -> dict[str, Any]:
    """Designs whose MDE (SE × ``scale``) reaches |effect|, at the same number of towns:
    ``by_seeds`` the fewest routes per town for each seed count in ``seeds`` (None:
    unreachable, σ_seed²/S alone exceeds the budget), ``cheapest`` the seed count ≤
    ``max_seeds`` needing the fewest tests, ``min_seeds`` the fewest seeds that can reach it
    at all (with unlimited routes)."""
    budget = (abs(effect) / (_z(alpha, power) * scale)) ** 2

    def row(s: int) -> dict[str, Any]:
        rt = _routes_per_town(vc, budget, s)
        return {"seeds": s, "routes_per_town": rt,
                "tests": None if rt is None else rt * vc.n_towns * s}

    ok = [r for s in range(2, max_seeds + 1) if (r := row(s))["tests"] is not None]
    return {"by_seeds": [row(int(s)) for s in seeds],
            "cheapest": min(ok, key=lambda r: r["tests"]) if ok else None,
            "min_seeds": ok[0]["seeds"] if ok else None}


def _clean(x: Any) -> Any:
    """JSON-ready (strict JSON has no NaN: NaN/inf → None)."""
    return json.loads(json.dumps(x), parse_constant=lambda _: None)


def _power(g: Grid, ba: dict, bb: dict, total_diff: dict, *, effect: float, alpha: float,
           power: float) -> dict[str, Any]:
    """MDE of this run and the design the paper's relative effect needs (module docstring)."""
    out: dict[str, Any] = {"alpha": alpha, "power": power, "effect_relative": effect,
                           "test": "two-sided z-test of the mean paired difference, variance "
                                   "from crossed route(town) + seed + residual components"}
    kw, vcs = {"alpha": alpha, "power": power}, {}
    for metric in ("collision_rate", "driving_score"):
        vb = _column(bb, g, metric)
        try:
            vcs[metric] = vc = variance_components(g, _column(ba, g, metric) - vb)
        except ValueError as e:
            out[metric] = {"error": str(e)}
            continue
        mde, ref = minimum_detectable_effect(vc, **kw), float(np.nanmean(vb))
        out[metric] = {"components": vc.to_dict(), "mde": mde, "reference_mean": ref,
                       "mde_relative": mde / ref if ref else math.nan}
    if (vc := vcs.get("collision_rate")) is None:
        return out
    c, ref_total, se_total = out["collision_rate"], total_diff["reference_total"], total_diff["se"]
    target, se0 = effect * c["reference_mean"], math.sqrt(vc.variance_of_mean())
    req = {"per_test": required_seeds_routes(vc, target, **kw), "per_test_no_seed_component":
           required_seeds_routes(dataclasses.replace(vc, seed=0.0), target, **kw)}
    if se0 > 0 and math.isfinite(se_total):
        req["total"] = required_seeds_routes(vc, effect * ref_total, scale=se_total / se0, **kw)
    c |= {"target": target, "required": req}
    mde_total = _z(alpha, power) * se_total
    out["total_collision_rate"] = {
        "se_bootstrap": se_total, "mde": mde_total, "reference_total": ref_total,
        "target": effect * ref_total, "mde_relative": mde_total / ref_total if ref_total else math.nan}
    return out

def summary(results: Sequence[RouteResult], *, reference: Sequence[RouteResult] | None = None,
            baseline: str = BASELINE, compared: Sequence[str] | None = None,
            power_against: str = "sw", n_resamples: int = N_RESAMPLES, seed: int = 0,
            confidence: float = 0.95, effect: float = PAPER_EFFECT, alpha: float = 0.05,
            power: float = 0.8) -> dict[str, Any]:
    """Every statistic of the module docstring for one suite, JSON-ready.

    ``results``: all methods' tests (expert and floor rows included); ``reference``: the
    expert's rows, the denominator of route completion (None: ``rollout.reference_results``
    picks them from ``results``; no expert → no driving score).  ``compared``: the rows paired
    against ``baseline`` (None: :func:`compared_methods`, every registered method); those that
    did not run are listed under ``skipped``; a method run on other tests than ``baseline``
    raises (``pair``)."""
    compared = compared_methods(baseline) if compared is None else compared
    if reference is None:
        from semi_torchrl.evaluation.rollout import reference_results
        reference = reference_results(results)
    scored = score_routes(list(results), None if reference is None else list(reference))
    opts = {"n_resamples": n_resamples, "seed": seed, "confidence": confidence}
    methods = list(dict.fromkeys(r.method for r in scored))
    out: dict[str, Any] = {
        "definitions": "semi_torchrl.evaluation.paired module docstring",
        "settings": {**opts, "baseline": baseline, "aggregates": "rliable definitions, own "
                     "implementation (not the rliable package)", "bootstrap": "two-level "
                     "crossed: seeds with replacement, routes with replacement within each town"},
        "reference": None if reference is None else sorted({r.method for r in reference}),
        "design": {}, "headline": {}, "iqm": {}, "paired": {}, "skipped": [], "power": None}
    for m in methods:
        by = {r.key[:3]: r for r in scored if r.method == m}
        g = Grid.of(by)
        has = [k for k in HEADLINE_METRICS if np.isfinite(_column(by, g, k)).any()]
        out["design"][m] = {"towns": list(g.towns), "routes_per_town": [len(r) for r in g.routes],
                            "seeds": list(g.seeds), "tests": len(by),
                            "failed": sum(r.failed for r in by.values())}
        out["headline"][m] = {k: bootstrap(total_stat(by, g, k), g, **opts) for k in has}
        out["iqm"][m] = {k: bootstrap(iqm_stat(_column(by, g, k)), g, **opts)
                         for k in PAIRED_METRICS if k in has}
    for other in compared:
        if missing := [m for m in (baseline, other) if m not in methods]:
            out["skipped"].append(f"{baseline} - {other}: {missing[0]} did not run")
            continue
        g, ba, bb = pair(scored, baseline, other)
        entry = out["paired"][other] = {}
        for k in PAIRED_METRICS:
            va, vb = _column(ba, g, k), _column(bb, g, k)
            if not (n_pairs := int(np.isfinite(va - vb).sum())):
                continue
            ta, tb = total_stat(ba, g, k), total_stat(bb, g, k)
            entry[k] = {"n_pairs": n_pairs, "n_dropped": len(va) - n_pairs,
                        "mean_difference": bootstrap(mean_stat(va - vb), g, **opts),
                        "total_difference": bootstrap(lambda w, ta=ta, tb=tb: ta(w) - tb(w), g, **opts)
                        | {"reference_total": out["headline"][other][k]["value"]},
                        "probability_of_improvement": bootstrap(
                            poi_stat(g, va, vb, HIGHER_IS_BETTER[k]), g, **opts)}
        if other == power_against and "collision_rate" in entry:
            out["power"] = _power(g, ba, bb, entry["collision_rate"]["total_difference"],
                                  effect=effect, alpha=alpha, power=power)
    return _clean(out)
