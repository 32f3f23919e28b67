"""Paired statistics for Table 2: SEMI − every other method on the same tests (bootstrap CIs,
rliable's aggregates, the design's power); the compared rows come from ``METHODS``.

Why: the Totals of Table 2 are one number per method, decided by one or two crashes, and the
Student-t columns (:mod:`~semi_torchrl.evaluation.stats`) treat tests as independent, which
they are not: a seed's tests share one trained policy, and every seed drives the same routes.

* **Pairing**: a test is ``(town, route, seed)``; two methods are compared only on exactly
  the same tests (``pair`` raises, naming what is missing).  A test failed (or lacking the
  metric) in either method leaves that metric's paired difference (``n_dropped``).
* **Bootstrap**: the crossed seed × route bootstrap of :mod:`~semi_torchrl.evaluation.crossed`
  (seeds with replacement, routes with replacement within each town, every drawn route crossed
  with every drawn seed); all statistics use the same weights, so SEMI's and the baseline's
  numbers move together.  Not rliable's stratified bootstrap, which resamples each task's runs
  on its own and would unpair the two methods' tests and ignore that seeds are shared.
* **Totals** (Table 2's "Total" rows) as :mod:`~semi_torchrl.evaluation.metrics` defines them.
* **rliable aggregates** (:mod:`~semi_torchrl.evaluation.aggregates`): IQM, probability of
  improvement P(SEMI better than Y) (lower collision rate is better), optimality gap and
  performance profile of the driving score; the point values are ``rliable.metrics``'s, the
  intervals the crossed bootstrap's.  The IQM and probability of improvement equal this
  module's former own implementation within float rounding (tests/test_rliable.py).
* **Power** (:mod:`~semi_torchrl.evaluation.power`): the minimum detectable effect of the
  design and the seeds × routes the paper's effect needs, from crossed variance components.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from semi_torchrl.evaluation.aggregates import (  # noqa: F401  (re-exported: the former home)
    OPTIMALITY_GAP,
    PROFILE_METRIC,
    PROFILE_TAUS,
    iqm,
    iqm_stat,
    optimality_gap,
    optimality_gap_stat,
    performance_profile,
    performance_profile_stat,
    poi_by_town,
    poi_stat,
    probability_of_improvement,
)
from semi_torchrl.evaluation.crossed import (  # noqa: F401
    N_RESAMPLES,
    Grid,
    Key,
    Stat,
    _column,
    _ratio,
    bootstrap,
    bootstrap_curve,
    mean_stat,
    resample_weights,
)
from semi_torchrl.evaluation.driving_score import score_routes
from semi_torchrl.evaluation.metrics import HIGHER_IS_BETTER, WEIGHTED_METRICS, RouteResult
from semi_torchrl.evaluation.power import (  # noqa: F401
    PAPER_EFFECT,
    SEED_OPTIONS,
    VarianceComponents,
    design_power,
    minimum_detectable_effect,
    required_seeds_routes,
    variance_components,
)
from semi_torchrl.methods import METHODS

BASELINE = "semi"
PAIRED_METRICS = ("collision_rate", "driving_score", "timesteps")
# success_rate: CARLA Leaderboard / Bench2Drive style (evaluation/route_records.py), beside the paper's five
HEADLINE_METRICS = ("collision_rate", "similarity", "avg_speed_kmh", "timesteps", "driving_score", "success_rate")


def compared_methods(baseline: str = BASELINE) -> tuple[str, ...]:
    """Every registered method but ``baseline`` (``register_method`` reaches the statistics)."""
    return tuple(m for m in METHODS if m != baseline)


def total_stat(by_key: Mapping[Key, RouteResult], grid: Grid, metric: str) -> Stat:
    """Table 2's Total of one method (survival-weighted or plain, as metrics.py defines it)."""
    v = _column(by_key, grid, metric)
    if metric not in WEIGHTED_METRICS:
        return mean_stat(v)
    ts = np.nan_to_num(_column(by_key, grid, "timesteps")) * np.isfinite(v)
    x, plain = np.nan_to_num(v) * ts, mean_stat(v)
    # no surviving frame at all: uniform weights, as metrics.py
    return lambda w: np.where((den := w @ ts) > 0, _ratio(w @ x, den), plain(w))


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


def _clean(x: Any) -> Any:
    """JSON-ready (strict JSON has no NaN: NaN/inf → None)."""
    return json.loads(json.dumps(x), parse_constant=lambda _: None)


def summary(results: Sequence[RouteResult], *, reference: Sequence[RouteResult] | None = None,
            baseline: str = BASELINE, compared: Sequence[str] | None = None,
            power_against: str = "sw", n_resamples: int = N_RESAMPLES, seed: int = 0,
            confidence: float = 0.95, effect: float = PAPER_EFFECT, alpha: float = 0.05,
            power: float = 0.8, profiles: bool = True) -> dict[str, Any]:
    """Every statistic of the module docstring for one suite, JSON-ready.

    ``results``: all methods' tests (expert and floor rows included); ``reference``: the
    expert's rows, the denominator of route completion (None: ``rollout.reference_results``
    picks them from ``results``; no expert → no driving score).  ``compared``: the rows paired
    against ``baseline`` (None: :func:`compared_methods`, every registered method); those that
    did not run are listed under ``skipped``; a method run on other tests than ``baseline``
    raises (``pair``).  ``profiles``: compute the performance profiles (False: an empty
    ``performance_profile``, e.g. for the town groups beside the Total)."""
    compared = compared_methods(baseline) if compared is None else compared
    if reference is None:
        from semi_torchrl.evaluation.rollout import reference_results
        reference = reference_results(results)
    scored = score_routes(list(results), None if reference is None else list(reference))
    opts = {"n_resamples": n_resamples, "seed": seed, "confidence": confidence}
    methods = list(dict.fromkeys(r.method for r in scored))
    out: dict[str, Any] = {
        "definitions": "semi_torchrl.evaluation.paired module docstring",
        "settings": {**opts, "baseline": baseline, "aggregates": "the rliable package's point "
                     "values (rliable.metrics), crossed-bootstrap intervals", "bootstrap": "two-level "
                     "crossed: seeds with replacement, routes with replacement within each town",
                     "optimality_gap_threshold": dict(OPTIMALITY_GAP)},
        "reference": None if reference is None else sorted({r.method for r in reference}),
        "design": {}, "headline": {}, "iqm": {}, "optimality_gap": {}, "performance_profile": {},
        "paired": {}, "skipped": [], "power": None}
    for m in methods:
        by = {r.key[:3]: r for r in scored if r.method == m}
        g = Grid.of(by)
        has = [k for k in HEADLINE_METRICS if np.isfinite(_column(by, g, k)).any()]
        out["design"][m] = {"towns": list(g.towns), "routes_per_town": [len(r) for r in g.routes],
                            "seeds": list(g.seeds), "tests": len(by),
                            "failed": sum(r.failed for r in by.values())}
        out["headline"][m] = {k: bootstrap(total_stat(by, g, k), g, **opts) for k in has}
        cols = {k: _column(by, g, k) for k in has}
        out["iqm"][m] = {k: bootstrap(iqm_stat(cols[k]), g, point=iqm(cols[k]), **opts)
                         for k in PAIRED_METRICS if k in has}
        out["optimality_gap"][m] = {k: bootstrap(optimality_gap_stat(cols[k], k), g,
                                                 point=optimality_gap(cols[k], k), **opts)
                                    for k in OPTIMALITY_GAP if k in has}
        if profiles and PROFILE_METRIC in has:
            out["performance_profile"][m] = {PROFILE_METRIC: {"tau": PROFILE_TAUS.tolist()} | bootstrap_curve(
                performance_profile_stat(cols[PROFILE_METRIC]), g,
                point=performance_profile(cols[PROFILE_METRIC]), **opts)}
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
                            poi_stat(g, va, vb, HIGHER_IS_BETTER[k]), g, **opts,
                            point=probability_of_improvement(poi_by_town(g, va), poi_by_town(g, vb),
                                                             HIGHER_IS_BETTER[k]))}
        if other == power_against and "collision_rate" in entry:
            out["power"] = design_power(g, ba, bb, entry["collision_rate"]["total_difference"],
                                        effect=effect, alpha=alpha, power=power)
    return _clean(out)
