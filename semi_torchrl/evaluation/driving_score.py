"""Route completion, infractions and the driving score: metrics a stopped car cannot win.

The paper's four metrics reward standing still (a car that brakes at reset never collides
and "survives" every frame), so next to them each route gets a CARLA-Leaderboard-style
score.  Definitions (all per route, over the frames up to the first ``done``):

* ``distance_m``: the final ``route_distance`` (metres driven along the planned route).
* ``vehicle_collision``: number of collision *events* with a vehicle (rising edges of
  ``crashed``: a contact lasting several frames is one collision).
* ``offroad``: number of times the ego left the road (rising edges of ``offroad``).
* ``blocked``: the env's "agent blocked" rule ended the route (no progress for 30 s while
  the lane ahead was free).  It has no penalty factor: the route simply ends there, so its
  distance, hence its completion, stops growing (as in the Leaderboard).
* ``min_speed``: the route's mean ego speed is below ``MIN_SPEED_RATIO`` (half) of the mean
  ``traffic_speed`` (the speed of the vehicles within 40 m, or the speed limit when there
  are none) over the same frames.
* ``route_completion`` (%) = ``min(100, 100 · distance_m / expert distance_m)`` with the
  expert's distance on the same (town, route, route seed, frame budget): routes no longer
  end when "completed", they run to the frame cap, so the expert's distance is the route
  length a good driver covers in that budget.  ``None`` when no expert result exists for
  the route (never a made-up denominator), or the expert drove 0 m.  The expert's own
  completion is computed the same way, so it is 100 on every route it drove at all (it is
  its own denominator; below 100 only where repeats of it differ).  Where the expert crashed
  or was blocked early, its short distance is the denominator and every method's completion
  there is capped at 100; the expert's driving score still pays its own penalty.
* ``driving_score`` = ``route_completion · infraction_penalty`` (``None`` when completion
  or any infraction input is missing).

The reference join happens at aggregation time (``score_routes``, called by
``metrics.aggregate_all(results, reference=...)``), not at rollout time: the expert row is
usually evaluated after the policy, and the streamed JSONL keeps only what one route
measured.  Environments that predate these keys give ``None`` everywhere here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from semi_torchrl.evaluation.metrics import RouteResult

__all__ = [
    "VEHICLE_COLLISION_PENALTY", "OFFROAD_PENALTY", "MIN_SPEED_PENALTY", "MIN_SPEED_RATIO",
    "INFRACTIONS", "DRIVING_KEYS", "count_events", "infraction_fields", "infraction_penalty",
    "route_completion", "reference_key", "reference_distances", "score_routes",
]

VEHICLE_COLLISION_PENALTY = 0.60
"""Factor per collision with a vehicle: the CARLA Leaderboard's "collisions with other
vehicles" coefficient (https://leaderboard.carla.org/#driving-score; 1.0 and 2.0)."""
OFFROAD_PENALTY = 0.65
"""Factor per departure from the road: the Leaderboard's "collisions with static elements"
(layout) coefficient.  highway-env has no kerbs or buildings, so leaving the road is the
closest thing to hitting the layout (the Leaderboard itself discounts off-road distance from
route completion instead; here off-road ends the route, so that would change nothing)."""
MIN_SPEED_PENALTY = 0.70
"""Factor for failing to keep a minimum speed: Leaderboard 2.0's coefficient for "failure to
maintain minimum speed" at its worst (the Leaderboard scales it by how slow the agent was; we
apply the flat 0.70 once per route)."""
MIN_SPEED_RATIO = 0.5
"""``min_speed`` infraction: mean ego speed below this fraction of the mean traffic speed."""

INFRACTIONS = ("vehicle_collision", "offroad", "blocked", "min_speed")
# Env keys read (optionally) for these metrics; older envs lack them.
DRIVING_KEYS = ("route_distance", "crashed", "offroad", "blocked", "traffic_speed")


def count_events(flags: Any) -> int:
    """Number of rising edges of a boolean series (a first-frame ``True`` counts)."""
    f = np.asarray(flags, dtype=bool).reshape(-1)
    if f.size == 0:
        return 0
    return int(f[0]) + int(np.count_nonzero(f[1:] & ~f[:-1]))


def infraction_fields(arrays: Mapping[str, np.ndarray | None], speed: np.ndarray) -> dict[str, Any]:
    """``distance_m`` and the infractions of one route from its (already cut) frame arrays.

    ``arrays`` maps the ``DRIVING_KEYS`` to 1-d arrays of the route's frames or ``None``
    (missing from the env); ``speed`` is the ego speed (m/s) of the same frames.
    """
    out: dict[str, Any] = dict.fromkeys(("distance_m", *INFRACTIONS))
    for key in ("route_distance", "traffic_speed"):
        a = arrays.get(key)
        if a is not None and not np.isfinite(a.astype(np.float64)).all():
            raise ValueError(f"non-finite {key} in rollout")
    if (d := arrays.get("route_distance")) is not None:
        out["distance_m"] = float(d[-1])
    if (c := arrays.get("crashed")) is not None:
        out["vehicle_collision"] = count_events(c)
    if (o := arrays.get("offroad")) is not None:
        out["offroad"] = count_events(o)
    if (b := arrays.get("blocked")) is not None:
        out["blocked"] = bool(np.asarray(b, dtype=bool).any())
    if (t := arrays.get("traffic_speed")) is not None:
        traffic = float(np.mean(t.astype(np.float64)))
        out["min_speed"] = bool(float(np.mean(speed)) < MIN_SPEED_RATIO * traffic)
    return out


def infraction_penalty(vehicle_collision: int, offroad: int, min_speed: bool) -> float:
    """Product of the Leaderboard factors: 0.60 per vehicle collision, 0.65 per departure
    from the road, 0.70 for a min-speed infraction; 1.0 for a clean route."""
    for name, n in (("vehicle_collision", vehicle_collision), ("offroad", offroad)):
        if isinstance(n, bool) or int(n) != n or n < 0:
            raise ValueError(f"{name} must be a count >= 0, got {n!r}")
    return (VEHICLE_COLLISION_PENALTY ** int(vehicle_collision) * OFFROAD_PENALTY ** int(offroad)
            * (MIN_SPEED_PENALTY if min_speed else 1.0))


def route_completion(distance_m: float | None, reference_m: float | None) -> float | None:
    """``min(100, 100 · distance / reference)``; None when either is missing or the
    reference is not a positive distance (no honest denominator)."""
    if distance_m is None or reference_m is None:
        return None
    if not (math.isfinite(reference_m) and reference_m > 0 and math.isfinite(distance_m)):
        return None
    return min(100.0, 100.0 * max(0.0, float(distance_m)) / float(reference_m))


def reference_key(r: RouteResult) -> tuple:
    """What must match for the expert's distance to be a route's denominator: town, route
    index, route seed and frame budget (the training seed does not: the route is the same)."""
    return (r.town, r.route, r.route_seed, r.max_steps)


def reference_distances(reference: Iterable[RouteResult]) -> dict[tuple, float]:
    """``{reference_key: mean distance_m}`` over the reference's finished routes."""
    acc: dict[tuple, list[float]] = {}
    for r in reference:
        if not r.failed and r.distance_m is not None:
            acc.setdefault(reference_key(r), []).append(float(r.distance_m))
    return {k: float(np.mean(v)) for k, v in acc.items()}


def _driving_score(r: RouteResult, completion: float | None) -> float | None:
    if completion is None or r.vehicle_collision is None or r.offroad is None or r.min_speed is None:
        return None
    return completion * infraction_penalty(r.vehicle_collision, r.offroad, r.min_speed)


def score_routes(
    results: Sequence[RouteResult], reference: Iterable[RouteResult] | None
) -> list[RouteResult]:
    """Copies of ``results`` with ``route_completion`` and ``driving_score`` (re)computed
    against ``reference`` (the expert's results on the same routes); with no reference, or
    for a route it lacks, both are None."""
    dist = reference_distances(reference) if reference is not None else {}
    out = []
    for r in results:
        comp = None if r.failed else route_completion(r.distance_m, dist.get(reference_key(r)))
        out.append(dataclasses.replace(r, route_completion=comp,
                                       driving_score=None if r.failed else _driving_score(r, comp)))
    return out
