"""Success rate, infractions per km, the driving score's spread and the Leaderboard-style
route records, on hand-made routes (no env is stepped)."""

import importlib.util
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from semi_torchrl.evaluation.driving_score import INFRACTIONS, score_routes
from semi_torchrl.evaluation.leaderboard import global_record, per_km, sample_std
from semi_torchrl.evaluation.metrics import RouteResult, aggregate_all
from semi_torchrl.evaluation.report import load_results, write_report
from semi_torchrl.evaluation.rollout import reference_results
from semi_torchrl.evaluation.route_records import (
    LEADERBOARD_KEYS,
    LEADERBOARD_NAMES,
    route_record,
    route_records,
    route_status,
)

ROOT = Path(__file__).resolve().parents[1]
CAP = 100


def route(method="semi", route=0, *, frames=CAP, distance=1500.0, crash=0, offroad=0,
          blocked=False, min_speed=False, town="town1", **kw):
    """One finished test as the env would have ended it: a crash or a departure ends it."""
    return RouteResult(town=town, route=route, seed=0, method=method, frames=frames,
                       collided=bool(crash or offroad), timesteps=frames, similarity=90.0,
                       avg_speed_kmh=30.0, collision_rate=0.0, route_seed=1_000_000 + route,
                       max_steps=CAP, distance_m=distance, vehicle_collision=crash, offroad=offroad,
                       blocked=blocked, min_speed=min_speed, **kw)


# clean to the cap over 1.5 km; a collision with a vehicle at frame 40, 0.5 km along
CLEAN, CRASH = route(route=0), route(route=1, frames=40, distance=500.0, crash=1)
# the expert: 1.5 km on both routes -> completion 100 and 33.3, driving score 100 and 20
EXPERT = [route("expert", 0), route("expert", 1)]


def test_success_rate_and_infractions_per_km_of_two_routes():
    agg = aggregate_all([CLEAN, CRASH])["semi"]["town1"]
    assert agg.success_rate == pytest.approx(50.0)  # 1 of 2 tests reached the cap clean
    assert agg.km_driven == pytest.approx(2.0)
    assert agg.infractions_per_km == {"vehicle_collision": pytest.approx(1 / 2.0), "offroad": 0.0,
                                      "blocked": 0.0, "min_speed": 0.0}
    assert agg.plain["success_rate"].n == 2 and agg.plain["success_rate"].half_width > 0
    assert math.isnan(agg.driving_score_std)  # no expert reference: no driving score


def test_driving_score_std_over_routes():
    aggs = aggregate_all([CLEAN, CRASH, *EXPERT], reference=EXPERT)
    semi = aggs["semi"]["Total"]
    assert semi.driving_score == pytest.approx((100.0 + 500 / 1500 * 100 * 0.6) / 2)
    assert semi.driving_score_std == pytest.approx(sample_std([100.0, 20.0]))
    assert semi.driving_score_std == pytest.approx(80.0 / math.sqrt(2))
    assert aggs["expert"]["Total"].driving_score_std == 0.0 and aggs["expert"]["Total"].success_rate == 100.0


@pytest.mark.parametrize("r, status, success", [
    (route(), "Perfect", True),
    (route(min_speed=True), "Completed", False),  # standing still behind traffic is no success
    (route(frames=40, crash=1), "Failed - Agent collided with a vehicle", False),
    (route(frames=40, offroad=1), "Failed - Agent left the road", False),
    (route(frames=40, blocked=True), "Failed - Agent got blocked", False),
    (route(blocked=True), "Failed - Agent got blocked", False),  # blocked on the last frame
    (route(frames=40), "Failed - Ended before the frame cap", False),
    (replace(route(), vehicle_collision=None, offroad=None, collided=True), "Failed - Agent collided", False),
    (RouteResult.failure(town="t", route=0, seed=0, method="m", reason="boom"), "Failed - Agent crashed", None),
    (RouteResult(town="t", route=0, seed=0, method="m", frames=10), "Unknown", None),  # no cap recorded
])
def test_status_and_success_of_each_ending(r, status, success):
    assert (route_status(r), r.success) == (status, success)
    assert r.success_rate == (None if success is None else 100.0 * success)


def test_record_field_names_follow_the_leaderboard():
    [scored] = score_routes([CRASH], EXPERT)
    rec = route_record(scored, index=3, route_length=1500.0, policy_frequency=5)
    assert {"index", "route_id", "status", "num_infractions", "infractions", "scores", "meta",
            "driving_score", "route_completion", "success"} <= set(rec)
    assert set(rec["scores"]) == {"score_route", "score_penalty", "score_composed"}
    assert {"route_length", "duration_game", "duration_system"} <= set(rec["meta"])
    assert tuple(rec["infractions"]) == LEADERBOARD_KEYS
    assert rec["infractions"]["collisions_vehicle"] == ["Agent collided with a vehicle at frame 40 "
                                                        "(500.0 m along the route)"]
    assert rec["infractions"]["outside_route_lanes"] == [] and rec["infractions"]["red_light"] == []
    assert rec["num_infractions"] == 1 and rec["status"] == "Failed - Agent collided with a vehicle"
    assert rec["scores"]["score_route"] == rec["route_completion"] == pytest.approx(100 / 3)
    assert rec["scores"]["score_penalty"] == pytest.approx(0.6)
    assert rec["scores"]["score_composed"] == rec["driving_score"] == pytest.approx(20.0)
    assert rec["meta"]["duration_game"] == pytest.approx(40 / 5) and rec["meta"]["route_length"] == 1500.0
    assert (rec["index"], rec["route_id"], rec["success"]) == (3, "town1_route1_seed0", False)
    assert set(LEADERBOARD_NAMES) == set(INFRACTIONS) and set(LEADERBOARD_NAMES.values()) <= set(LEADERBOARD_KEYS)
    with pytest.raises(ValueError, match="policy_frequency"):
        route_record(scored, index=0, policy_frequency=0)


def test_unrecorded_kinds_are_none_and_a_standstill_has_no_rate():
    old = RouteResult(town="t", route=0, seed=0, method="m", frames=CAP, max_steps=CAP)
    rec = route_record(old, index=0)
    assert rec["infractions"]["collisions_vehicle"] is None and rec["infractions"]["route_dev"] == []
    assert per_km([(1, 0.0)]) is None and per_km([(None, 10.0)]) is None  # no honest denominator
    assert per_km([(1, 3.5e-15)]) is None  # a standing car's float noise is not a distance
    assert per_km([(1, 500.0), (0, 1500.0), (3, None)]) == pytest.approx(0.5)


def test_global_record_downgrades_status_and_rates_per_km():
    scored = score_routes([CLEAN, CRASH], EXPERT)
    g = global_record(route_records(scored, EXPERT))
    assert g["status"] == "Failed" and g["meta"]["exceptions"] == [
        ["town1_route1_seed0", 1, "Failed - Agent collided with a vehicle"]]
    assert g["infractions"]["collisions_vehicle"] == pytest.approx(0.5)
    assert g["infractions"]["vehicle_blocked"] == 0.0 and set(g["infractions"]) == set(LEADERBOARD_KEYS)
    assert g["scores_mean"]["score_composed"] == pytest.approx(60.0)
    assert g["scores_std_dev"]["score_composed"] == pytest.approx(80.0 / math.sqrt(2))
    assert (g["success_rate"], g["meta"]["total_length"], g["meta"]["km_driven"]) == (50.0, 3000.0, 2.0)
    assert global_record(route_records([CLEAN]))["scores_std_dev"]["score_penalty"] is None  # n = 1


def test_results_json_and_report_carry_them(tmp_path):
    results = [CLEAN, CRASH, *EXPERT]
    paths = write_report(results, tmp_path, title="t", reference=reference_results(results),
                         policy_frequency=5)
    data = json.loads(paths["json"].read_text())
    cell = data["aggregates"]["semi"]["town1"]
    assert cell["success_rate"] == 50.0 and cell["driving_score_std"] == pytest.approx(80 / math.sqrt(2))
    assert cell["infractions_per_km"]["vehicle_collision"] == pytest.approx(0.5)
    row = next(r for r in data["routes"] if r["method"] == "semi" and r["route"] == 1)
    assert (row["success"], row["status"]) == (False, "Failed - Agent collided with a vehicle")
    assert row["infractions"] == {"collisions_vehicle": 1, "outside_route_lanes": 0,
                                  "vehicle_blocked": 0, "min_speed_infractions": 0}
    assert row["driving_score"] == pytest.approx(20.0) and row["route_completion"] == pytest.approx(100 / 3)
    recs = [r for r in data["records"] if r["method"] == "semi"]
    assert [r["route_id"] for r in recs] == ["town1_route0_seed0", "town1_route1_seed0"]
    assert [r["status"] for r in recs] == ["Perfect", "Failed - Agent collided with a vehicle"]
    assert data["global_records"]["semi"]["Total"]["success_rate"] == 50.0
    assert data["global_records"]["expert"]["town1"]["status"] == "Perfect"
    md = paths["markdown"].read_text()
    assert "## Success rate and infractions per km" in md
    assert "| semi | town1 | 2 | 50.0 | 60.0 ± 56.6 | 2.00 | 0.500 | 0.000 | 0.000 | 0.000 |" in md
    assert "plot_success_rate" in paths
    back = {r.key: r for r in load_results(paths["json"])}  # the derived keys are dropped on reading
    assert back[CRASH.key] == score_routes([CRASH], EXPERT)[0]


def test_table2_compact_carries_the_rates():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    spec = importlib.util.spec_from_file_location("table2", ROOT / "benchmarks" / "table2.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    cell = mod.compact([CLEAN, CRASH, *EXPERT])["semi"]["Total"]
    assert cell["success_rate"] == 50.0 and cell["km_driven"] == 2.0
    assert cell["infractions_per_km"]["vehicle_collision"] == pytest.approx(0.5)
    assert json.loads(json.dumps(cell, allow_nan=False)) == cell  # strict JSON: no NaN left
