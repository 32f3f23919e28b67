"""Success rate, infractions per km and score spreads of a method in a town (or in total).

Why: these are the numbers the CARLA Leaderboard (per-km infraction rates, the scores'
standard deviation), Bench2Drive and MetaDrive (success rate) print, so a reader can set ours
beside theirs.  Per-test definitions (success, status, the Leaderboard names of our infraction
kinds) are :mod:`semi_torchrl.evaluation.route_records`; these are their aggregates.

Over the *finished* tests of a cell (failed tests, where the policy raised, are excluded from
every metric in this project and listed instead):

* ``success_rate`` (%): successful tests / tests whose success is known × 100 (it is
  ``metrics.METRICS``' ``success_rate``, the plain mean of 100 · success per test, so it has
  the same mean ± CI and paired statistics as the other metrics).
* ``km_driven``: Σ ``distance_m`` / 1000 over the tests that recorded a distance.
* ``infractions_per_km[kind]`` = Σ events of ``kind`` / Σ km driven, over the tests that
  recorded both (a blocked or min-speed test is one event).  As the Leaderboard, which divides
  by the km driven along the route (route length × completion), all tests of the cell are
  pooled; unlike it (``max(km, 0.001)``), a cell that drove less than ``MIN_KM`` (1 m, its
  floor) has ``None``, not a rate of thousands per km (a standing car's ``route_distance`` is
  float noise of 1e-15 m, which would give 1e17 blocks per km).  Our ``offroad`` is per km too (the Leaderboard's
  ``outside_route_lanes`` total is km driven off-lane, not a rate).
* ``driving_score_std``: the sample standard deviation (n − 1) of the driving score over tests;
  NaN (``null`` in JSON) with fewer than two (the Leaderboard writes 0 for a single route).

``global_record`` summarises Leaderboard-style records the way the Leaderboard's
``GlobalRecord`` does (``scores_mean``, ``scores_std_dev``, ``infractions`` per km under its
keys, ``meta.total_length``, ``meta.exceptions``, ``status``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from semi_torchrl.evaluation.driving_score import INFRACTIONS
from semi_torchrl.evaluation.route_records import COMPLETED, LEADERBOARD_KEYS, PERFECT, UNKNOWN

if TYPE_CHECKING:
    from semi_torchrl.evaluation.metrics import Aggregate, RouteResult

__all__ = ["MIN_KM", "per_km", "sample_std", "outcome_fields", "global_record", "global_records",
           "outcomes_markdown", "KIND_LABELS"]

KIND_LABELS = {"vehicle_collision": "Vehicle collisions/km", "offroad": "Off-road/km",
               "blocked": "Blocked/km", "min_speed": "Min speed/km"}
MIN_KM = 0.001
"""Below this many km driven (1 m: the Leaderboard's floor) a per-km rate is None."""
_SCORES = ("score_composed", "score_route", "score_penalty")
TOTAL = "Total"
MISSING = "—"


def per_km(pairs: Iterable[tuple[float | None, float | None]]) -> float | None:
    """Σ events / Σ km over ``(events, distance_m)`` pairs where both are known; None when no
    pair is known or they drove less than ``MIN_KM`` (no honest rate)."""
    known = [(float(n), float(d)) for n, d in pairs if n is not None and d is not None]
    km = sum(d for _, d in known) / 1000.0
    if not known or not km >= MIN_KM:
        return None
    return sum(n for n, _ in known) / km


def sample_std(values: Iterable[float | None]) -> float:
    """Standard deviation with n − 1 over the non-None values; NaN with fewer than two."""
    v = np.asarray([float(x) for x in values if x is not None], dtype=np.float64)
    return float(v.std(ddof=1)) if v.size >= 2 else math.nan


def outcome_fields(ok: Sequence[RouteResult]) -> dict[str, Any]:
    """``km_driven``, ``infractions_per_km`` and ``driving_score_std`` of a cell's finished
    tests (the ``Aggregate`` fields of the same names)."""
    dists = [r.distance_m for r in ok if r.distance_m is not None]
    return {
        "km_driven": sum(dists) / 1000.0 if dists else math.nan,
        "infractions_per_km": {k: per_km((getattr(r, k), r.distance_m) for r in ok) for k in INFRACTIONS},
        "driving_score_std": sample_std(r.driving_score for r in ok),
    }


def _mean(values: Iterable[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None]
    return float(np.mean(v)) if v else None


def global_record(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The Leaderboard ``GlobalRecord`` of some route records (``route_records.route_record``):
    scores' means and sample std (None where fewer values than that needs), infractions per km
    under the Leaderboard keys, status downgraded Perfect → Completed → Failed, failed routes
    under ``meta.exceptions``; plus ours: ``success_rate`` (%), ``n_routes``."""
    if not records:
        raise ValueError("global_record needs at least one route record")
    scores = {k: [r["scores"][k] for r in records] for k in _SCORES}
    std = {k: sample_std(v) for k, v in scores.items()}
    statuses = [r["status"] for r in records]
    status = ("Failed" if any(s.startswith("Failed") for s in statuses) else
              UNKNOWN if UNKNOWN in statuses else COMPLETED if COMPLETED in statuses else PERFECT)
    lengths = [r["meta"]["route_length"] for r in records]
    games = [r["meta"]["duration_game"] for r in records]
    known = [r["success"] for r in records if r["success"] is not None]
    return {
        "index": -1, "route_id": -1, "status": status,
        "infractions": {k: per_km((None if r["infractions"][k] is None else len(r["infractions"][k]),
                                   r["meta"]["distance_driven"]) for r in records)
                        for k in LEADERBOARD_KEYS},
        "scores_mean": {k: _mean(v) for k, v in scores.items()},
        "scores_std_dev": {k: None if math.isnan(s) else s for k, s in std.items()},
        "meta": {"total_length": None if None in lengths else float(sum(lengths)),
                 "km_driven": _km_driven(records),
                 "duration_game": None if None in games else float(sum(games)),
                 "duration_system": None,
                 "exceptions": [[r["route_id"], r["index"], r["status"]] for r in records
                                if r["status"].startswith("Failed")]},
        "success_rate": 100.0 * sum(known) / len(known) if known else None,
        "n_routes": len(records),
    }


def _km_driven(records: Sequence[Mapping[str, Any]]) -> float | None:
    """Σ ``meta.distance_driven`` / 1000 over records that have one (None: none has)."""
    d = [r["meta"]["distance_driven"] for r in records if r["meta"]["distance_driven"] is not None]
    return sum(d) / 1000.0 if d else None


def global_records(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{method: {town: global record, ..., "Total": global record}}``."""
    by: dict[str, dict[str, list]] = {}
    for r in records:
        by.setdefault(r["method"], {}).setdefault(r["town_name"], []).append(r)
    return {m: {t: global_record(rs) for t, rs in towns.items()}
            | {TOTAL: global_record([r for rs in towns.values() for r in rs])}
            for m, towns in by.items()}


def _fmt(v: float | None, spec: str) -> str:
    return MISSING if v is None or not math.isfinite(v) else spec.format(v)


def outcomes_markdown(aggs: Mapping[str, Mapping[str, Aggregate]], scopes: Sequence[str]) -> list[str]:
    """The report's section: per method and scope (towns, then Total) the success rate, the
    driving score ± its standard deviation, km driven and each kind's infractions per km."""
    out = ["## Success rate and infractions per km (CARLA Leaderboard / Bench2Drive style)", "",
           "Success: the test drove to the frame cap with no vehicle collision, road departure, "
           "block or min-speed infraction (a car that stands still is not blocked behind traffic, "
           "so min speed is what fails it). Infractions per km: events / km driven along the route, the cell's tests "
           "pooled. Driving score: mean ± standard deviation over tests (n − 1). Per-route "
           "records with the Leaderboard's field names: `records` in results.json; per-cell "
           "Leaderboard global records: `global_records`.", ""]
    cells = [(m, s, per[s]) for m, per in aggs.items() for s in scopes if s in per]
    if not any(a.plain["success_rate"].n or math.isfinite(a.km_driven) for _, _, a in cells):
        return out + ["> **Not available**: these results recorded neither a frame cap nor a "
                      "distance (results older than the town suite).", ""]
    out += ["| Method | Scope | Tests | Success Rate(%) | Driving Score ± sd | km driven | "
            + " | ".join(KIND_LABELS[k] for k in INFRACTIONS) + " |", "|" + "---|" * (6 + len(INFRACTIONS))]
    for method, scope, a in cells:
        ds = _fmt(a.driving_score, "{:.1f}")
        ds += "" if ds == MISSING else f" ± {_fmt(a.driving_score_std, '{:.1f}').replace(MISSING, 'n/a')}"
        rates = [_fmt(a.infractions_per_km.get(k), "{:.3f}") for k in INFRACTIONS]
        out.append(f"| {method} | {scope} | {a.n_tests - a.n_failed} | "
                   f"{_fmt(a.success_rate, '{:.1f}')} | {ds} | {_fmt(a.km_driven, '{:.2f}')} | "
                   + " | ".join(rates) + " |")
    return out + [""]
