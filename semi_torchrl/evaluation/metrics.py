"""Evaluation metrics of paper §5.1, per route, per town and in total.

The paper names four metrics (after Anzalone et al.) but defines them only in words;
this module fixes one exact reading so every method is scored identically.

Per route (one test = one rollout of one route with one seed, paper: "each model will
run test once"; stopped by the env at 2500 frames or at a collision):

* ``frames`` F: frames driven. A rollout is cut after its first ``("next","done")``,
  because frames after it belong to an auto-reset episode, not to this route.
* ``collision_rate`` (%) = collision frames / F × 100 ("crash rate of a single frame").
* ``timesteps`` (surviving frames) = number of frames before the first collision frame,
  or F if the route never collided ("the number of frames without collision").
* ``similarity`` (%) = mean over the F frames of
  ``s_t = max(0, cos(heading_error_t)) · max(0, 1 − |lateral_offset_t| / tol)`` × 100,
  ``tol`` = ``DEFAULT_LATERAL_TOLERANCE_M`` = 2.0 m: half of a 4 m lane, so a vehicle
  centred on the lane heading along it scores 1, one whose centre reaches the lane edge
  or that is perpendicular (or reversed) scores 0.  ("alignment between vehicle and
  planned road"; the paper gives no formula.)
* ``avg_speed_kmh`` = mean over the F frames of speed (m/s) × 3.6.

Ours, not the paper's (metrics a car that stands still cannot win; definitions and the
Leaderboard coefficients in
:mod:`semi_torchrl.evaluation.driving_score`), ``None`` when the env lacks their keys:

* ``distance_m``: final ``route_distance`` (m along the planned route).
* infractions: ``vehicle_collision`` (count of collisions with vehicles), ``offroad`` (count
  of road departures), ``blocked`` (the env's agent-blocked rule ended the route),
  ``min_speed`` (mean speed < half the mean ``traffic_speed``).
* ``route_completion`` (%) = min(100, 100 · distance_m / the expert's distance_m on the same
  town, route, route seed and frame budget); needs the expert's results
  (``aggregate_all(results, reference=expert_results)``), else ``None``.
* ``driving_score`` = route_completion × 0.60^collisions × 0.65^offroad × 0.70^min_speed.
* ``success_rate`` (%) per test: 100 if it drove to the frame cap with no vehicle collision,
  road departure, block or min-speed infraction, else 0 (``route_records.route_success``);
  a cell's is the plain mean.  Cells also carry ``infractions_per_km``, ``km_driven`` and ``driving_score_std``
  (:mod:`semi_torchrl.evaluation.leaderboard`); each test's CARLA-Leaderboard-style record
  (``status``, named infraction lists) is :mod:`semi_torchrl.evaluation.route_records`.

Town (paper: "weight of routes: model's surviving frames in one route divided by
surviving frames in [all] routes"): collision rate, similarity and average speed are
``Σ_i w_i m_i`` with ``w_i = timesteps_i / Σ_j timesteps_j`` over the town's tests
(all routes × seeds).  If every test has 0 surviving frames the weights fall back to
uniform (``Aggregate.uniform_fallback``).  Caveat of the paper's scheme: a test that
crashes on its first frame has weight 0, so its 100 % collision rate does not count;
the plain mean ± CI table exists to show that side.
Average timesteps and our metrics (over the tests that have them) are plain means over
tests: weighting timesteps by themselves (Σt²/Σt) does not reproduce the paper, while the
plain mean does (the Total of Table 2 is the plain mean of the town columns, e.g.
OREO (1216+534+840+1318+1010)/5 = 983.6 → 984).

Total (paper: "the sum of weighted metrics from all towns"): ``Σ_k W_k m_k`` with
``W_k = S_k / Σ_l S_l``, ``S_k`` = town k's surviving frames.  Because ``m_k`` is itself
survival-weighted, this equals pooling all tests of all towns with
``w_i = timesteps_i / Σ_all timesteps``, which is how it is computed.  This reproduces
Table 2's Total columns from its town columns to rounding for OREO, CNN and SEMI
(SW's collision rate and speed Totals are off by more than rounding in the paper
itself).  Total timesteps = all surviving frames / number of tests (= mean of the town
columns when towns have equal test counts, as in the paper).

Plain statistics: ``mean_ci`` gives mean ± Student-t 95 % CI over tests (routes and
seeds pooled); it and the t distribution live in :mod:`semi_torchrl.evaluation.stats`
(``scipy.stats``) and are re-exported here.  With n = 1 the CI is
undefined and reported as NaN; with n = 0 the mean is NaN too.

Failed tests (policy raised, produced NaN, ...) are recorded as ``RouteResult`` with
``failed=True`` and a ``reason``; they are excluded from every metric mean and weight
but counted (``Aggregate.n_failed``) and listed (``Aggregate.failures``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from semi_torchrl.evaluation.driving_score import (
    DRIVING_KEYS,
    INFRACTIONS,
    infraction_fields,
    score_routes,
)
from semi_torchrl.evaluation.leaderboard import outcome_fields

# Re-exported: the rollout readers moved to rollout_arrays.py, the CI statistics to stats.py;
# existing imports from here keep working.
from semi_torchrl.evaluation.rollout_arrays import (  # noqa: F401
    DEFAULT_LATERAL_TOLERANCE_M,
    ROLLOUT_KEYS,
    frame_similarity,
    read_array,
)
from semi_torchrl.evaluation.route_records import infraction_counts, route_status, route_success
from semi_torchrl.evaluation.stats import (  # noqa: F401
    MetricSummary,
    mean_ci,
    t_cdf,
    t_quantile,
)

KMH_PER_MS = 3.6
# The paper's four metrics, in Table 2 order.
PAPER_METRICS = ("collision_rate", "similarity", "avg_speed_kmh", "timesteps")
# Ours: None where the env or the expert reference lacks what they need.
DRIVING_METRICS = ("driving_score", "route_completion", "success_rate", "distance_m")
METRICS = (*PAPER_METRICS, *DRIVING_METRICS)
# Direction of "best" used for bolding; speed follows the paper, which bolds the highest.
HIGHER_IS_BETTER = {m: m != "collision_rate" for m in METRICS}
# Metrics the paper survival-weights; the others are plain means (see module docstring).
WEIGHTED_METRICS = ("collision_rate", "similarity", "avg_speed_kmh")
_FLOAT_FIELDS = ("similarity", "avg_speed_kmh", "collision_rate")
_CASTS = {"route": int, "seed": int, "frames": int, "collision_frames": int, "timesteps": int,
          "route_seed": int, "max_steps": int, "distance_m": float, "vehicle_collision": int,
          "offroad": int, "blocked": bool, "min_speed": bool, "route_completion": float,
          "driving_score": float}  # None stays None
# Read and dropped from older result files: the final route_progress (gone from the env).
_LEGACY_FIELDS = ("completion",)
# Written by to_dict for readers of the files, recomputed from the fields, so dropped on reading.
DERIVED_FIELDS = ("success", "status", "infractions")


def check_metric(metric: str) -> str:
    """Return ``metric`` or raise a ValueError naming the valid ones (typos fail loudly)."""
    if metric not in METRICS:
        raise ValueError(f"unknown metric {metric!r}; expected one of {METRICS}")
    return metric


@dataclass
class RouteResult:
    """Metrics of one test (town, route, seed, method); the unit everything aggregates."""

    town: str
    route: int
    seed: int
    method: str
    frames: int = 0
    collision_frames: int = 0
    collided: bool = False
    timesteps: int = 0
    similarity: float = math.nan
    avg_speed_kmh: float = math.nan
    collision_rate: float = math.nan
    route_seed: int | None = None  # the env reset seed of the route
    max_steps: int | None = None  # the frame budget it ran under
    distance_m: float | None = None
    vehicle_collision: int | None = None
    offroad: int | None = None
    blocked: bool | None = None
    min_speed: bool | None = None
    route_completion: float | None = None  # set against a reference (score_routes)
    driving_score: float | None = None  # likewise
    failed: bool = False
    reason: str = ""

    @property
    def key(self) -> tuple[str, int, int, str]:
        return (self.town, self.route, self.seed, self.method)

    @property
    def success(self) -> bool | None:
        """Drove to the frame cap with no collision, departure, block or min-speed infraction."""
        return route_success(self)

    @property
    def success_rate(self) -> float | None:
        """This test's share of a success rate: 100 or 0 (None: unknown); the metric's value."""
        return None if (ok := self.success) is None else 100.0 * ok

    @classmethod
    def failure(
        cls, *, town: str, route: int, seed: int, method: str, reason: str, frames: int = 0
    ) -> RouteResult:
        """A test that produced no metrics; kept so failures are counted, not hidden."""
        if not reason:
            raise ValueError("a failed route needs a reason")
        return cls(town=town, route=int(route), seed=int(seed), method=method,
                   frames=int(frames), failed=True, reason=str(reason))

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe dict: NaN becomes None (strict JSON has no NaN); then the derived
        ``success``, Leaderboard ``status`` and ``infractions`` {Leaderboard key: events}."""
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in asdict(self).items()} | {
            "success": self.success, "status": route_status(self), "infractions": infraction_counts(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RouteResult:
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names - set(_LEGACY_FIELDS) - set(DERIVED_FIELDS)
        if unknown:
            raise ValueError(f"unknown RouteResult fields: {sorted(unknown)}")
        kw = {k: v for k, v in d.items() if k in names}
        for k in _FLOAT_FIELDS:
            if k in kw:
                kw[k] = math.nan if kw[k] is None else float(kw[k])
        for k, kind in _CASTS.items():
            if kw.get(k) is not None:
                kw[k] = kind(kw[k])
        return cls(**kw)


def route_metrics(
    source: Any,
    *,
    town: str,
    route: int,
    method: str,
    seed: int = 0,
    lateral_tolerance_m: float = DEFAULT_LATERAL_TOLERANCE_M,
    route_seed: int | None = None,
    max_steps: int | None = None,
) -> RouteResult:
    """Score one test from a TorchRL rollout (shape [T]) or a mapping of arrays.

    ``source`` is a TensorDict as returned by ``env.rollout`` (keys read under "next"),
    or a mapping with keys ``collision``, ``speed``, ``route_heading_error``,
    ``route_lateral_offset`` and optionally ``done`` and the ``DRIVING_KEYS``
    (``route_distance``, ``crashed``, ``offroad``, ``blocked``, ``traffic_speed``; each
    missing one leaves its fields None).  ``route_seed`` and ``max_steps`` (the frame
    budget) are recorded for the expert-reference join.  Raises ValueError on empty,
    mismatched or non-finite input; the caller decides whether to record that as
    ``RouteResult.failure``.
    """
    arrs = {k: read_array(source, k, True) for k in ROLLOUT_KEYS}
    done = read_array(source, "done", False)
    extra = {k: read_array(source, k, False) for k in DRIVING_KEYS}
    lengths = {k: a.size for k, a in arrs.items()}
    if done is not None:
        lengths["done"] = done.size
    lengths |= {k: a.size for k, a in extra.items() if a is not None}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"mismatched rollout lengths: {lengths}")
    n = next(iter(lengths.values()))
    if n == 0:
        raise ValueError("empty rollout: a route needs at least one frame")
    if done is not None and done.astype(bool).any():
        n = int(np.argmax(done.astype(bool))) + 1  # frames after done belong to a reset
    coll = arrs["collision"][:n].astype(bool)
    speed = arrs["speed"][:n].astype(np.float64)
    he = arrs["route_heading_error"][:n].astype(np.float64)
    lo = arrs["route_lateral_offset"][:n].astype(np.float64)
    for name, a in (("speed", speed), ("route_heading_error", he), ("route_lateral_offset", lo)):
        if not np.isfinite(a).all():
            raise ValueError(f"non-finite {name} in rollout")
    collided = bool(coll.any())
    timesteps = int(np.argmax(coll)) if collided else n
    driving = infraction_fields({k: None if a is None else a[:n] for k, a in extra.items()}, speed)
    return RouteResult(
        town=str(town), route=int(route), seed=int(seed), method=str(method),
        frames=n, collision_frames=int(coll.sum()), collided=collided, timesteps=timesteps,
        similarity=float(frame_similarity(he, lo, lateral_tolerance_m).mean() * 100.0),
        avg_speed_kmh=float(speed.mean() * KMH_PER_MS),
        collision_rate=float(coll.sum() / n * 100.0),
        route_seed=None if route_seed is None else int(route_seed),
        max_steps=None if max_steps is None else int(max_steps),
        **driving,
    )


# ---------------------------------------------------------------- aggregation


def metric_values(results: Iterable[RouteResult], metric: str) -> list[float]:
    """Values of ``metric`` over the non-failed tests (optional metrics: where present)."""
    check_metric(metric)
    return [float(getattr(r, metric)) for r in results
            if not r.failed and getattr(r, metric) is not None]


@dataclass
class Aggregate:
    """One cell column of Table 2: a method in a town (or "Total").

    ``driving_score``/``route_completion``/``success_rate``/``distance_m``: plain means (NaN:
    no test has one); ``infractions``: totals over finished tests (None: key absent);
    ``n_unreferenced``: finished tests with a distance but no expert reference;
    ``km_driven``, ``infractions_per_km``, ``driving_score_std``: ``leaderboard.outcome_fields``."""

    scope: str
    method: str
    n_tests: int
    n_failed: int
    frames: int
    surviving_frames: int
    weighted: dict[str, float]
    plain: dict[str, MetricSummary]
    uniform_fallback: bool = False
    failures: list[dict[str, Any]] = field(default_factory=list)
    driving_score: float = math.nan
    route_completion: float = math.nan
    distance_m: float = math.nan
    infractions: dict[str, int | None] = field(default_factory=dict)
    n_unreferenced: int = 0
    success_rate: float = math.nan
    km_driven: float = math.nan
    infractions_per_km: dict[str, float | None] = field(default_factory=dict)
    driving_score_std: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)

        def clean(x: Any) -> Any:
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        return clean(d)


def _aggregate(results: Sequence[RouteResult], scope: str) -> Aggregate:
    results = sorted(results, key=lambda r: r.key)  # sums in one order, whichever worker finished first
    if not results:
        raise ValueError("cannot aggregate an empty list of route results")
    methods = {r.method for r in results}
    if len(methods) != 1:
        raise ValueError(f"aggregate one method at a time, got {sorted(methods)}")
    keys = [r.key for r in results]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})
        raise ValueError(f"duplicate (town, route, seed, method) results: {dup}")
    ok = [r for r in results if not r.failed]
    surv = np.asarray([r.timesteps for r in ok], dtype=np.float64)
    total = float(surv.sum())
    uniform = bool(ok) and total == 0
    w = surv / total if total > 0 else np.full(len(ok), 1.0 / max(len(ok), 1))
    weighted: dict[str, float] = {}
    for m in WEIGHTED_METRICS:
        weighted[m] = float(np.dot(w, [getattr(r, m) for r in ok])) if ok else math.nan
    plain = {m: mean_ci(metric_values(ok, m)) for m in METRICS}
    weighted |= {m: plain[m].mean for m in METRICS if m not in WEIGHTED_METRICS}
    counts = {k: [int(getattr(r, k)) for r in ok if getattr(r, k) is not None] for k in INFRACTIONS}
    infractions = {k: sum(v) if v else None for k, v in counts.items()}
    return Aggregate(
        scope=scope, method=results[0].method, n_tests=len(results),
        n_failed=len(results) - len(ok), frames=sum(r.frames for r in ok),
        surviving_frames=int(total), weighted=weighted, plain=plain, uniform_fallback=uniform,
        failures=[{"town": r.town, "route": r.route, "seed": r.seed, "reason": r.reason}
                  for r in results if r.failed],
        driving_score=plain["driving_score"].mean, route_completion=plain["route_completion"].mean,
        distance_m=plain["distance_m"].mean, infractions=infractions,
        n_unreferenced=sum(r.distance_m is not None and r.route_completion is None for r in ok),
        success_rate=plain["success_rate"].mean, **outcome_fields(ok),
    )


def aggregate_town(results: Sequence[RouteResult]) -> Aggregate:
    """Survival-weighted metrics of one method in one town (all its routes and seeds)."""
    towns = {r.town for r in results}
    if len(towns) > 1:
        raise ValueError(f"aggregate_town needs one town, got {sorted(towns)}")
    return _aggregate(results, next(iter(towns)) if towns else "")


def aggregate_total(results: Sequence[RouteResult]) -> Aggregate:
    """Table 2 "Total" of one method: survival-weighted over all tests of all towns."""
    return _aggregate(results, "Total")


def aggregate_all(
    results: Iterable[RouteResult], reference: Iterable[RouteResult] | None = None
) -> dict[str, dict[str, Aggregate]]:
    """``{method: {town: Aggregate, ..., "Total": Aggregate}}`` for every method present.

    ``reference``: the expert's results on the same routes, the denominator of route
    completion (``score_routes``); None leaves route completion and driving score empty.
    """
    by: dict[str, dict[str, list[RouteResult]]] = {}
    for r in score_routes(list(results), None if reference is None else list(reference)):
        if r.town == "Total":
            raise ValueError('"Total" is reserved for the all-town column; rename the town')
        by.setdefault(r.method, {}).setdefault(r.town, []).append(r)
    if not by:
        raise ValueError("no route results to aggregate")
    out: dict[str, dict[str, Aggregate]] = {}
    for method, towns in by.items():
        out[method] = {t: aggregate_town(rs) for t, rs in towns.items()}
        out[method]["Total"] = aggregate_total([r for rs in towns.values() for r in rs])
    return out
