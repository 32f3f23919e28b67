"""How a test ended, and its record in the CARLA Leaderboard's results-JSON layout.

Why: readers compare driving agents by the numbers the CARLA Leaderboard, Bench2Drive and
MetaDrive print (success rate, infractions per km, per-route records with named infraction
lists).  This module gives each test those fields, named as the Leaderboard 2.0 statistics
manager (``leaderboard/utils/statistics_manager.py``) names them, so a script written for
Leaderboard results can read ours; the aggregates are :mod:`semi_torchrl.evaluation.leaderboard`.

**Success** (Bench2Drive / MetaDrive "success rate", our reading for highway-env): a test
succeeds when it drove to the frame cap (``frames >= max_steps``: routes here have no goal,
they run to the cap) with no collision with a vehicle, no road departure and no block, i.e.
the env truncated it instead of terminating it (``semi_torchrl/envs/driving_env.py``: ``terminated`` =
crashed or offroad or blocked, ``truncated`` = the cap), *and* without the min-speed
infraction (``MIN_SPEED_VOIDS_SUCCESS``).  Why the last condition, where Bench2Drive ignores
min speed: there a success also needs the route's goal reached, which a stopped car never
does; here routes have no goal, and the blocked rule spares a car standing behind traffic
(it needs a free lane ahead) or one the cap stops first (30 s = the 150-frame cap of the
reduced preset).  Without it the zero and stop rows "succeed" on every route of the reduced
Table 2's clean suite (15 of 15 each, benchmarks/results/table2_reduced_stats.json) and the CNN
row, which mostly stops, on 91 %; with it the zero and stop rows score 0 %, the CNN 42 %.
``None`` (unknown) for a failed test (the policy raised: excluded from every metric, as
everywhere in the project), for a result that did not record its frame cap, and when the
min-speed infraction was not recorded.

**Status** (the Leaderboard's ``status`` string):

==========================================  ==============================================
ours                                        ``status``
==========================================  ==============================================
success (no infraction at all)              ``Perfect``
reached the cap with a min-speed infraction ``Completed`` (not a success)
ended by a collision with a vehicle         ``Failed - Agent collided with a vehicle`` (*)
ended by leaving the road                   ``Failed - Agent left the road`` (*)
ended by the agent-blocked rule             ``Failed - Agent got blocked``
a collision of a kind not recorded          ``Failed - Agent collided`` (*)
ended before the cap, cause not recorded    ``Failed - Ended before the frame cap`` (*)
the policy raised (``RouteResult.failed``)  ``Failed - Agent crashed`` (software crash)
no frame cap recorded                       ``Unknown`` (*)
==========================================  ==============================================

(*) ours: the Leaderboard does not end a route at a collision, and always knows its route.

**Infractions** (project kind -> Leaderboard key; each event one description string):

* ``vehicle_collision`` -> ``collisions_vehicle`` (Leaderboard label "Collisions with vehicles")
* ``offroad`` -> ``outside_route_lanes`` (label "Off-road infractions"; the Leaderboard's is a
  share of the route driven off-lane, ours one event per departure, which ends the route;
  its penalty is the 0.65 of ``driving_score.OFFROAD_PENALTY``)
* ``blocked`` -> ``vehicle_blocked`` ("Agent blocked")
* ``min_speed`` -> ``min_speed_infractions`` ("Min speed infractions")
* always empty, highway-env has nothing they count: ``collisions_pedestrian``,
  ``collisions_layout`` (no static objects: leaving the road is ``outside_route_lanes``),
  ``red_light``, ``stop_infraction``, ``yield_emergency_vehicle_infractions``,
  ``scenario_timeouts``, ``route_dev`` (a route is a lane sequence, leaving it means leaving
  the road) and ``route_timeout`` (routes end at the frame cap by design, not by a timeout).

A kind the env did not record (results older than the driving keys) is ``None``, not ``[]``.

**Record** (one dict per test, Leaderboard ``RouteRecord`` fields first): ``index``,
``route_id`` (``<town>_route<route>_seed<seed>``), ``status``, ``num_infractions``,
``infractions`` {key: [descriptions]}, ``scores`` {``score_route`` = route completion (%),
``score_penalty`` = the infraction penalty factor, ``score_composed`` = driving score},
``meta`` {``route_length`` = the expert's distance on the route (m: the denominator of route
completion, ``None`` without a reference), ``duration_game`` = frames / policy frequency (s,
``None`` when the frequency is not given), ``duration_system`` (``None``: not measured),
``distance_driven`` (m), ``frames``, ``max_steps``}; then ours, flat: ``town_name``, ``method``,
``route``, ``seed``, ``route_seed``, ``success``, ``driving_score``, ``route_completion``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from semi_torchrl.evaluation.driving_score import (
    INFRACTIONS,
    infraction_penalty,
    reference_distances,
    reference_key,
)

if TYPE_CHECKING:
    from semi_torchrl.evaluation.metrics import RouteResult

__all__ = [
    "LEADERBOARD_KEYS", "LEADERBOARD_NAMES", "MIN_SPEED_VOIDS_SUCCESS", "route_success", "route_status", "infraction_counts",
    "infraction_descriptions", "route_penalty", "route_id", "route_record", "route_records",
]

LEADERBOARD_NAMES = {"vehicle_collision": "collisions_vehicle", "offroad": "outside_route_lanes",
                     "blocked": "vehicle_blocked", "min_speed": "min_speed_infractions"}
"""Project infraction kind -> Leaderboard 2.0 infraction key."""
# Every infraction key of a Leaderboard 2.0 route record, in its order.
LEADERBOARD_KEYS = ("collisions_layout", "collisions_pedestrian", "collisions_vehicle", "red_light",
                    "stop_infraction", "outside_route_lanes", "min_speed_infractions",
                    "yield_emergency_vehicle_infractions", "scenario_timeouts", "route_dev",
                    "vehicle_blocked", "route_timeout")

PERFECT, COMPLETED, UNKNOWN = "Perfect", "Completed", "Unknown"
_ENDINGS = (("vehicle_collision", "Failed - Agent collided with a vehicle"),
            ("offroad", "Failed - Agent left the road"), ("blocked", "Failed - Agent got blocked"))
_SOFTWARE_CRASH = "Failed - Agent crashed"  # the Leaderboard's words for an agent that raised
_EARLY = "Failed - Ended before the frame cap"
_COLLIDED = "Failed - Agent collided"
MIN_SPEED_VOIDS_SUCCESS = True
"""A min-speed infraction makes a test that reached the cap clean no success (module docstring)."""


def _count(r: RouteResult, kind: str) -> int | None:
    """Events of ``kind`` in ``r`` (blocked / min speed: 0 or 1); None when not recorded."""
    v = getattr(r, kind)
    return None if v is None else int(v)


def route_success(r: RouteResult) -> bool | None:
    """Drove to the frame cap with no vehicle collision, road departure, block or min-speed
    infraction (module docstring); None for a failed test, one without a recorded frame cap,
    or one whose min speed was not recorded."""
    if r.failed or r.max_steps is None:
        return None
    if r.frames < r.max_steps or r.collided or r.blocked:
        return False
    if any(_count(r, k) for k in ("vehicle_collision", "offroad")):
        return False
    if not MIN_SPEED_VOIDS_SUCCESS:
        return True
    return None if r.min_speed is None else not r.min_speed


def route_status(r: RouteResult) -> str:
    """The Leaderboard-style ``status`` string of ``r`` (table in the module docstring)."""
    if r.failed:
        return _SOFTWARE_CRASH
    if r.max_steps is None:
        return UNKNOWN
    for kind, status in _ENDINGS:
        if _count(r, kind):
            return status
    if r.collided:  # a result older than the kinds of collision
        return _COLLIDED
    if r.frames < r.max_steps:
        return _EARLY
    return COMPLETED if r.min_speed else PERFECT


def infraction_counts(r: RouteResult) -> dict[str, int | None]:
    """``{Leaderboard key: events}`` for the kinds the project records (None: not recorded)."""
    return {LEADERBOARD_NAMES[k]: _count(r, k) for k in INFRACTIONS}


def _describe(r: RouteResult, kind: str, i: int, n: int) -> str:
    """One event's description.  A collision, a road departure and a block each end the route
    (the env terminates), so the last event of those is on the last frame, at the route's final
    distance; any earlier one (a flag that rose twice) has no recorded place and is numbered."""
    what = {"vehicle_collision": "Agent collided with a vehicle", "offroad": "Agent left the road",
            "blocked": "Agent got blocked"}
    if kind == "min_speed":
        return (f"Agent's mean speed ({r.avg_speed_kmh:.1f} km/h) was below half of the "
                "surrounding traffic's mean speed")
    if i == n and r.distance_m is not None:
        return f"{what[kind]} at frame {r.frames} ({r.distance_m:.1f} m along the route)"
    return f"{what[kind]} (event {i} of {n})"


def infraction_descriptions(r: RouteResult) -> dict[str, list[str] | None]:
    """Every Leaderboard infraction key -> a description per event (``[]``: none; ``None``:
    the kind was not recorded for this test)."""
    out: dict[str, list[str] | None] = {k: [] for k in LEADERBOARD_KEYS}
    for kind in INFRACTIONS:
        n = _count(r, kind)
        out[LEADERBOARD_NAMES[kind]] = None if n is None else [
            _describe(r, kind, i, n) for i in range(1, n + 1)]
    return out


def route_penalty(r: RouteResult) -> float | None:
    """The route's infraction penalty factor (``score_penalty``); None when an input is missing."""
    if r.failed or r.vehicle_collision is None or r.offroad is None or r.min_speed is None:
        return None
    return infraction_penalty(r.vehicle_collision, r.offroad, r.min_speed)


def route_id(r: RouteResult) -> str:
    """``<town>_route<route>_seed<seed>``: unique per method, readable in a diff."""
    return f"{r.town}_route{r.route}_seed{r.seed}"


def route_record(r: RouteResult, *, index: int, route_length: float | None = None,
                 policy_frequency: float | None = None) -> dict[str, Any]:
    """The Leaderboard-style record of one (already scored: ``score_routes``) test.

    ``route_length``: the reference (expert) distance of the route in m, the denominator of its
    route completion; ``policy_frequency``: env steps per simulated second, for ``duration_game``.
    """
    if policy_frequency is not None and not policy_frequency > 0:
        raise ValueError(f"policy_frequency must be > 0 Hz or None, got {policy_frequency!r}")
    infractions = infraction_descriptions(r)
    return {
        "index": int(index), "route_id": route_id(r), "status": route_status(r),
        "num_infractions": sum(len(v) for v in infractions.values() if v),
        "infractions": infractions,
        "scores": {"score_route": r.route_completion, "score_penalty": route_penalty(r),
                   "score_composed": r.driving_score},
        "meta": {"route_length": route_length,
                 "duration_game": None if policy_frequency is None or r.failed
                 else round(r.frames / float(policy_frequency), 3),
                 "duration_system": None, "distance_driven": r.distance_m,
                 "frames": r.frames, "max_steps": r.max_steps}
                | ({"exception": r.reason} if r.failed else {}),
        "town_name": r.town, "method": r.method, "route": r.route, "seed": r.seed,
        "route_seed": r.route_seed, "success": route_success(r),
        "driving_score": r.driving_score, "route_completion": r.route_completion,
    }


def route_records(results: Sequence[RouteResult], reference: Iterable[RouteResult] | None = None,
                  *, policy_frequency: float | None = None) -> list[dict[str, Any]]:
    """Records of ``results`` in (method, town, route, seed) order, indexed per method.

    ``results`` should already carry route completion and driving score (``score_routes``);
    ``reference`` (the expert's results) gives each record its ``route_length``."""
    dist = reference_distances(reference) if reference is not None else {}
    out, seen = [], {}
    for r in sorted(results, key=lambda x: (x.method, x.town, x.route, x.seed)):
        i = seen[r.method] = seen.get(r.method, -1) + 1
        out.append(route_record(r, index=i, route_length=dist.get(reference_key(r)),
                                policy_frequency=policy_frequency))
    return out
