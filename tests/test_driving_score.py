"""Route completion against the expert, the Leaderboard penalty, the stop row.

Synthetic rollouts built by hand with the connected-town env's keys (no env is stepped)."""

import importlib.util
import json
import math
import sys
from dataclasses import fields
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from semi_torchrl.evaluation.driving_score import (
    MIN_SPEED_PENALTY,
    OFFROAD_PENALTY,
    VEHICLE_COLLISION_PENALTY,
    count_events,
    infraction_penalty,
    route_completion,
    score_routes,
)
from semi_torchrl.evaluation.metrics import RouteResult, aggregate_all, route_metrics
from semi_torchrl.evaluation.report import load_results, write_report
from semi_torchrl.evaluation.rollout import BASELINES, reference_results, stop_policy, zero_policy
from semi_torchrl.pipeline.config import EvalSection, EvaluateConfig

ROOT = Path(__file__).resolve().parents[1]
BOOL_KEYS = ("collision", "crashed", "offroad", "blocked", "done")


def rollout(**arrays):
    """A TensorDict shaped like ``env.rollout``: batch [T], every leaf [T, 1] under "next"."""
    t = len(arrays["speed"])
    base = {"route_heading_error": [0.0] * t, "route_lateral_offset": [0.0] * t}
    nxt = {k: torch.tensor(v, dtype=torch.bool if k in BOOL_KEYS else torch.float32)[:, None]
           for k, v in {**base, **arrays}.items()}
    return TensorDict({"next": TensorDict(nxt, [t]), "action": torch.zeros(t, 3)}, [t])


def drive(method="semi", *, speed=(10.0, 10.0, 10.0, 10.0), traffic=(10.0,) * 4,
          distance=(2.0, 4.0, 6.0, 8.0), crashed=(0, 0, 0, 0), offroad=(0, 0, 0, 0),
          blocked=(0, 0, 0, 0), done=None, town="town1", route=0, max_steps=4):
    coll = [int(c or o) for c, o in zip(crashed, offroad, strict=True)]
    td = rollout(speed=list(speed), traffic_speed=list(traffic), route_distance=list(distance),
                 crashed=list(crashed), offroad=list(offroad), blocked=list(blocked),
                 collision=coll, done=list(done or [0] * (len(speed) - 1) + [1]),
                 speed_limit=[13.9] * len(speed))
    return route_metrics(td, town=town, route=route, method=method, route_seed=1_000_000 + route,
                         max_steps=max_steps)


# ---------------------------------------------------------------- per route
def test_route_fields_from_a_rollout_with_the_new_keys():
    r = drive(crashed=(0, 1, 1, 0), offroad=(0, 0, 0, 1), distance=(1.0, 2.5, 2.5, 3.0))
    assert r.distance_m == pytest.approx(3.0)  # the last frame's route_distance
    assert (r.vehicle_collision, r.offroad, r.blocked, r.min_speed) == (1, 1, False, False)
    assert (r.route_seed, r.max_steps) == (1_000_000, 4)
    assert r.collision_rate == pytest.approx(75.0)  # the paper's metric is unchanged
    # frames after the first done belong to an auto-reset episode: not counted
    cut = drive(crashed=(0, 0, 1, 1), done=(0, 1, 0, 0), blocked=(0, 1, 0, 0))
    assert (cut.frames, cut.vehicle_collision, cut.blocked, cut.distance_m) == (2, 0, True, 4.0)


def test_collisions_count_events_not_frames():
    assert count_events([0, 1, 1, 0, 1]) == 2
    assert count_events([1, 1, 0]) == 1 and count_events([]) == 0


def test_min_speed_rule_is_half_the_mean_traffic_speed():
    # mean ego speed 5 vs mean traffic 10: exactly half is not below half
    assert drive(speed=(0.0, 10.0, 0.0, 10.0), traffic=(10.0,) * 4).min_speed is False
    assert drive(speed=(0.0, 9.9, 0.0, 10.0), traffic=(10.0,) * 4).min_speed is True
    # the traffic mean is over the route's frames, not per frame
    assert drive(speed=(6.0,) * 4, traffic=(4.0, 4.0, 16.0, 16.0)).min_speed is False
    assert drive(speed=(0.0,) * 4, traffic=(0.0,) * 4).min_speed is False  # stopped traffic


def test_old_env_without_the_keys_gives_none_and_bad_values_raise():
    td = rollout(speed=[1.0, 1.0], collision=[0, 0])
    r = route_metrics(td, town="t", route=0, method="m")
    assert all(getattr(r, k) is None for k in ("distance_m", "vehicle_collision", "offroad",
                                               "blocked", "min_speed", "route_completion"))
    with pytest.raises(ValueError, match="non-finite route_distance"):
        drive(distance=(1.0, math.nan, 2.0, 3.0))
    arr = {"collision": [0, 0], "speed": [1.0, 1.0], "route_heading_error": [0.0, 0.0],
           "route_lateral_offset": [0.0, 0.0], "route_distance": [1.0]}
    with pytest.raises(ValueError, match="mismatched"):
        route_metrics(arr, town="t", route=0, method="m")


# ---------------------------------------------------------------- penalty, completion
def test_penalty_arithmetic():
    assert (VEHICLE_COLLISION_PENALTY, OFFROAD_PENALTY, MIN_SPEED_PENALTY) == (0.60, 0.65, 0.70)
    assert infraction_penalty(0, 0, False) == 1.0
    assert infraction_penalty(2, 1, True) == pytest.approx(0.6 * 0.6 * 0.65 * 0.7)
    with pytest.raises(ValueError, match="count"):
        infraction_penalty(-1, 0, False)


def test_route_completion_against_the_expert_reference():
    assert route_completion(50.0, 200.0) == pytest.approx(25.0)
    assert route_completion(300.0, 200.0) == 100.0  # capped
    assert route_completion(50.0, None) is None and route_completion(None, 10.0) is None
    assert route_completion(5.0, 0.0) is None  # no honest denominator
    expert = [drive("expert", distance=(50, 100, 150, 200)),
              drive("expert", route=1, distance=(10, 20, 30, 40), crashed=(0, 0, 0, 1))]
    policy = [drive(distance=(20, 40, 60, 80), crashed=(0, 1, 0, 0), speed=(1.0,) * 4),
              drive(route=1, distance=(20, 40, 60, 80)),
              drive(route=2, distance=(20, 40, 60, 80)),  # the expert did not drive route 2
              drive(route=0, distance=(20, 40, 60, 80), max_steps=8, town="town2")]
    scored = score_routes(policy, expert)
    assert scored[0].route_completion == pytest.approx(40.0)  # 80 of the expert's 200 m
    # one collision (0.60) and min speed (1 m/s vs 10 m/s traffic: 0.70)
    assert scored[0].driving_score == pytest.approx(40.0 * 0.6 * 0.7)
    assert scored[1].route_completion == 100.0 and scored[1].driving_score == 100.0
    assert scored[2].route_completion is None and scored[2].driving_score is None
    assert scored[3].route_completion is None  # other town / frame budget: no join
    own = score_routes(expert, expert)
    assert [r.route_completion for r in own] == [100.0, 100.0]
    assert own[1].driving_score == pytest.approx(60.0)  # the expert pays its own collision
    assert all(r.route_completion is None for r in score_routes(policy, None))


def test_missing_or_failed_expert_gives_none_never_a_number(tmp_path):
    policy = [drive(), drive(route=1)]
    aggs = aggregate_all(policy)  # no reference
    tot = aggs["semi"]["Total"]
    assert math.isnan(tot.route_completion) and math.isnan(tot.driving_score)
    assert tot.distance_m == pytest.approx(8.0) and tot.n_unreferenced == 2
    failed = RouteResult.failure(town="town1", route=0, seed=0, method="expert", reason="boom")
    scored = score_routes(policy, [failed])
    assert all(r.route_completion is None for r in scored)
    paths = write_report(policy, tmp_path, title="no expert")
    data = json.loads(paths["json"].read_text())
    cell = data["aggregates"]["semi"]["Total"]
    assert cell["route_completion"] is None and cell["driving_score"] is None
    assert cell["distance_m"] == pytest.approx(8.0) and data["reference"] is None
    assert "not computed" in paths["markdown"].read_text()


def test_aggregates_per_town_and_total_with_ci():
    expert = [drive("expert", route=i, town=t) for t in ("town1", "town2") for i in range(2)]
    policy = [drive(route=0, distance=(1, 2, 3, 4)), drive(route=1),
              drive(route=0, town="town2", distance=(1, 2, 3, 6), crashed=(0, 0, 0, 1)),
              drive(route=1, town="town2", speed=(0.0,) * 4, distance=(0, 0, 0, 0))]
    aggs = aggregate_all(policy + expert, reference=expert)
    # town1: 50 and 100 %; town2: 75 % x 0.6 = 45 and 0 (stopped, min speed)
    assert aggs["semi"]["town1"].driving_score == pytest.approx(75.0)
    assert aggs["semi"]["town2"].driving_score == pytest.approx(22.5)
    assert aggs["semi"]["town2"].route_completion == pytest.approx(37.5)
    tot = aggs["semi"]["Total"]
    assert tot.driving_score == pytest.approx((50 + 100 + 45 + 0) / 4)
    assert tot.plain["driving_score"].n == 4 and tot.plain["driving_score"].half_width > 0
    assert tot.infractions == {"vehicle_collision": 1, "offroad": 0, "blocked": 0, "min_speed": 1}
    assert aggs["expert"]["Total"].route_completion == pytest.approx(100.0)


# ---------------------------------------------------------------- report, results.json
def test_results_json_and_report_carry_the_new_columns(tmp_path):
    expert = [drive("expert", route=i) for i in range(2)]
    stop = [drive("stop", route=i, speed=(0.0,) * 4, distance=(0.0,) * 4) for i in range(2)]
    policy = [drive(route=0, crashed=(0, 0, 0, 1)), drive(route=1, distance=(1, 2, 3, 4))]
    results = policy + expert + stop
    paths = write_report(results, tmp_path, title="t", reference=reference_results(results))
    data = json.loads(paths["json"].read_text())
    for method in ("semi", "expert", "stop"):
        for scope in ("town1", "Total"):
            cell = data["aggregates"][method][scope]
            assert {"driving_score", "route_completion", "distance_m", "infractions",
                    "weighted", "plain", "n_tests"} <= set(cell), (method, scope)
    assert data["aggregates"]["stop"]["Total"]["driving_score"] == 0.0
    assert data["aggregates"]["stop"]["Total"]["weighted"]["timesteps"] == 4  # survives all
    assert data["aggregates"]["semi"]["Total"]["driving_score"] == pytest.approx((60 + 50) / 2)
    assert data["reference"] == {"methods": ["expert"], "routes": 2}
    assert {r["route_completion"] for r in data["routes"] if r["method"] == "expert"} == {100.0}
    md = paths["markdown"].read_text()
    assert "Driving Score" in md and "Route Completion(%)" in md and "Distance(m)" in md
    assert "| stop | 2 | 0 | 0 | 0 | 2 | 0 |" in md  # the infraction summary row
    assert {"plot_driving_score", "plot_route_completion", "plot_distance_m"} <= set(paths)
    back = {r.key: r for r in load_results(paths["json"])}
    assert back[("town1", 0, 0, "semi")].driving_score == pytest.approx(60.0)


def test_round_trip_and_legacy_completion_key():
    r = drive()
    assert RouteResult.from_dict(json.loads(json.dumps(r.to_dict()))) == r
    old = {**RouteResult(town="t", route=0, seed=0, method="m").to_dict(), "completion": 40.0}
    assert RouteResult.from_dict(old).route_completion is None  # dropped, not reinterpreted


# ---------------------------------------------------------------- the stop row
def test_stop_baseline_is_registered_and_brakes_fully():
    assert list(BASELINES) == ["expert", "zero", "stop"]
    assert [n for n, b in BASELINES.items() if b.reference] == ["expert"]
    td = TensorDict({"speed": torch.rand(5, 1)}, [5])
    assert torch.equal(BASELINES["stop"].make(None)(td)["action"],
                       torch.tensor([[0.0, 1.0, 0.0]]).expand(5, 3))
    assert torch.equal(stop_policy()(TensorDict({"speed": torch.ones(1)}, []))["action"],
                       torch.tensor([0.0, 1.0, 0.0]))
    assert (zero_policy()(td.clone())["action"] == 0).all()


def test_every_baseline_has_a_config_flag_and_the_recipe_adds_the_stop_row(monkeypatch):
    for schema in (EvaluateConfig, EvalSection):
        assert set(BASELINES) <= {f.name for f in fields(schema)}, schema
    assert EvalSection().stop and not EvaluateConfig().stop  # main job: all three rows
    from semi_torchrl.utils.config import ConfigError, compose_config

    spec = importlib.util.spec_from_file_location("recipe_evaluate", ROOT / "recipes" / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, mod)  # its dataclass looks itself up there
    spec.loader.exec_module(mod)
    cfg = compose_config(mod.CONFIGS, "evaluate", ["stop=true", "expert=true"], schema=EvaluateConfig)
    assert [(r.label, r.method) for r in mod.load_rows(cfg)] == [("expert", "expert"), ("stop", "stop")]
    with pytest.raises(ConfigError, match="stop=true"):
        mod.load_rows(compose_config(mod.CONFIGS, "evaluate", [], schema=EvaluateConfig))


def test_main_job_summary_has_the_driving_score():
    from semi_torchrl.pipeline.stages import summarize

    s = summarize([drive(route=0, crashed=(0, 0, 0, 1)), drive("expert", route=0),
                   drive("stop", route=0, speed=(0.0,) * 4, distance=(0.0,) * 4)])
    assert s["semi"]["driving_score"] == pytest.approx(60.0) and s["semi"]["vehicle_collision"] == 1
    assert s["stop"]["driving_score"] == 0.0 and s["stop"]["min_speed"] == 1
    assert s["expert"]["route_completion"] == 100.0
