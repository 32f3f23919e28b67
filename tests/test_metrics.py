"""Metrics of paper §5.1 on synthetic rollouts with hand-computed values."""

import json
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from semi_torchrl.evaluation.metrics import (
    RouteResult,
    aggregate_all,
    aggregate_total,
    aggregate_town,
    frame_similarity,
    mean_ci,
    metric_values,
    route_metrics,
    t_quantile,
)

# 6 frames; collision and done at index 3, so frames 4-5 belong to an auto-reset episode.
ARRAYS = {
    "collision": [0, 0, 0, 1, 0, 0],
    "speed": [10.0, 10.0, 20.0, 20.0, 99.0, 99.0],
    "route_heading_error": [0.0, math.pi / 3, 0.0, math.pi, 0.0, 0.0],
    "route_lateral_offset": [0.0, 0.0, 1.0, 0.0, 5.0, 5.0],
    "done": [0, 0, 0, 1, 0, 0],
    "route_distance": [1.0, 2.0, 3.0, 4.0, 0.0, 0.0],
}


def _rollout(arrays):
    """A TensorDict shaped like TorchRL ``env.rollout`` output: batch [T], leaves [T, 1]."""
    t = len(arrays["speed"])
    nxt = {
        k: torch.tensor(v, dtype=torch.bool if k in ("collision", "done") else torch.float32)[:, None]
        for k, v in arrays.items()
    }
    return TensorDict({"next": TensorDict(nxt, [t]), "action": torch.zeros(t, 3)}, [t])


def _check_hand_values(r):
    # frames cut at done: 4.  one collision frame -> 1/4 = 25 %.  first collision at index 3.
    assert (r.frames, r.collision_frames, r.collided, r.timesteps) == (4, 1, True, 3)
    assert r.collision_rate == pytest.approx(25.0)
    # s = [1, cos(60°)=0.5, 1·(1-1/2)=0.5, max(0,cos 180°)=0] -> mean 0.5
    assert r.similarity == pytest.approx(50.0, abs=1e-4)
    assert r.avg_speed_kmh == pytest.approx(15.0 * 3.6)  # mean(10,10,20,20) m/s
    assert r.distance_m == pytest.approx(4.0)  # route_distance at the done frame
    assert r.route_completion is None and r.driving_score is None  # needs a reference
    assert r.vehicle_collision is None and r.min_speed is None  # keys absent from this env
    assert not r.failed


def test_route_metrics_from_arrays_and_rollout_agree():
    a = route_metrics(ARRAYS, town="Town1", route=2, method="SEMI", seed=7)
    b = route_metrics(_rollout(ARRAYS), town="Town1", route=2, method="SEMI", seed=7)
    _check_hand_values(a)
    _check_hand_values(b)
    assert a.key == ("Town1", 2, 7, "SEMI")


def test_route_without_collision_or_distance():
    arr = {k: v for k, v in ARRAYS.items() if k not in ("done", "route_distance")}
    arr["collision"] = [0] * 6
    arr["route_progress"] = [0.5] * 6  # the old env's key is ignored
    r = route_metrics(arr, town="T", route=0, method="m")
    assert (r.frames, r.timesteps, r.collision_frames, r.collided) == (6, 6, 0, False)
    assert r.collision_rate == 0.0 and r.distance_m is None


def test_frame_similarity_tolerance_and_bounds():
    s = frame_similarity([0.0, 0.0, 0.0, math.pi / 2, -0.5], [0.5, -2.0, 3.0, 0.0, 0.0], 2.0)
    assert s == pytest.approx([0.75, 0.0, 0.0, 0.0, math.cos(0.5)], abs=1e-12)
    assert frame_similarity([0.0], [1.0], lateral_tolerance_m=4.0) == pytest.approx([0.75])


@pytest.mark.parametrize(
    "change, match",
    [
        ({"speed": []}, "mismatched"),
        ({"speed": [1.0] * 5}, "mismatched"),
        ({"speed": [math.nan] * 6}, "non-finite"),
        ({"collision": None}, "required key 'collision'"),
    ],
)
def test_route_metrics_bad_input(change, match):
    arr = {**ARRAYS, **change}
    with pytest.raises(ValueError, match=match):
        route_metrics(arr, town="T", route=0, method="m")


def test_route_metrics_empty_and_wrong_shape():
    empty = {k: [] for k in ARRAYS}
    with pytest.raises(ValueError, match="empty rollout"):
        route_metrics(empty, town="T", route=0, method="m")
    batched = TensorDict({"next": TensorDict({"speed": torch.zeros(2, 3, 1)}, [2, 3])}, [2, 3])
    with pytest.raises(ValueError, match="one route"):
        route_metrics(batched, town="T", route=0, method="m")
    with pytest.raises(ValueError, match="lateral_tolerance_m"):
        route_metrics(ARRAYS, town="T", route=0, method="m", lateral_tolerance_m=0.0)


def _rr(town, route, ts, col, sim, spd, seed=0, method="SEMI", distance=None):
    return RouteResult(town=town, route=route, seed=seed, method=method, frames=ts + 1,
                       collision_frames=int(col > 0), collided=col > 0, timesteps=ts,
                       similarity=sim, avg_speed_kmh=spd, collision_rate=col,
                       distance_m=distance)


A = [_rr("TownA", 0, 100, 2.0, 80.0, 20.0, distance=50.0),
     _rr("TownA", 1, 300, 0.0, 90.0, 30.0, distance=100.0)]
B = [_rr("TownB", 0, 600, 1.0, 60.0, 10.0)]


def test_town_survival_weighting():
    a = aggregate_town(A)
    # weights 100/400 = 0.25 and 0.75
    assert a.weighted["collision_rate"] == pytest.approx(0.25 * 2.0)
    assert a.weighted["similarity"] == pytest.approx(0.25 * 80 + 0.75 * 90)
    assert a.weighted["avg_speed_kmh"] == pytest.approx(0.25 * 20 + 0.75 * 30)
    assert a.weighted["timesteps"] == pytest.approx(200.0)  # plain mean
    assert a.weighted["distance_m"] == pytest.approx(75.0) == a.distance_m  # plain mean
    assert (a.scope, a.n_tests, a.n_failed, a.surviving_frames) == ("TownA", 2, 0, 400)
    assert a.plain["similarity"].mean == pytest.approx(85.0)


def test_total_weights_towns_by_surviving_frames():
    t = aggregate_total(A + B)
    # W_A = 400/1000, W_B = 600/1000 applied to the town values == pooling all routes
    assert t.weighted["collision_rate"] == pytest.approx(0.4 * 0.5 + 0.6 * 1.0)
    assert t.weighted["similarity"] == pytest.approx(0.4 * 87.5 + 0.6 * 60.0)
    assert t.weighted["avg_speed_kmh"] == pytest.approx(0.4 * 27.5 + 0.6 * 10.0)
    assert t.weighted["timesteps"] == pytest.approx(1000 / 3)
    assert t.scope == "Total" and t.surviving_frames == 1000
    # distance only where present
    assert t.plain["distance_m"].n == 2 and t.weighted["distance_m"] == pytest.approx(75.0)
    allagg = aggregate_all(A + B)
    assert set(allagg["SEMI"]) == {"TownA", "TownB", "Total"}
    assert allagg["SEMI"]["Total"].weighted == t.weighted


def test_zero_survival_falls_back_to_uniform():
    rs = [_rr("T", 0, 0, 100.0, 10.0, 1.0), _rr("T", 1, 0, 50.0, 30.0, 3.0)]
    a = aggregate_town(rs)
    assert a.uniform_fallback
    assert a.weighted["collision_rate"] == pytest.approx(75.0)


def test_mean_ci_matches_hand_t_interval():
    s = mean_ci([1.0, 2.0, 3.0, 4.0])
    # sd = sqrt(5/3); t_{0.975, 3} = 3.182446305 (tables); hw = t * sd / 2
    hw = 3.182446305 * math.sqrt(5 / 3) / 2
    assert (s.mean, s.n) == (2.5, 4)
    assert s.half_width == pytest.approx(hw, rel=1e-8)
    assert (s.low, s.high) == pytest.approx((2.5 - hw, 2.5 + hw))
    assert mean_ci([1.0, 3.0], confidence=0.9).half_width == pytest.approx(6.313751515, rel=1e-8)
    one = mean_ci([5.0])
    assert one.mean == 5.0 and math.isnan(one.half_width) and one.n == 1
    assert math.isnan(mean_ci([]).mean)
    assert t_quantile(0.975, 1) == pytest.approx(12.70620474, rel=1e-8)
    assert t_quantile(0.025, 10) == pytest.approx(-2.228138852, rel=1e-8)
    with pytest.raises(ValueError):
        mean_ci([1.0], confidence=1.5)
    with pytest.raises(ValueError, match="non-finite"):
        mean_ci([1.0, math.nan])


def test_stats_module_and_metrics_reexports_are_the_same():
    """The t statistics live in stats.py; the old import path from metrics.py still works."""
    from semi_torchrl.evaluation import metrics, stats

    for name in ("MetricSummary", "mean_ci", "t_cdf", "t_quantile"):
        assert getattr(metrics, name) is getattr(stats, name)
    # t_cdf: symmetric, 1/2 at 0, inverse of t_quantile; df=1 is Cauchy (closed form).
    assert stats.t_cdf(0.0, 7) == pytest.approx(0.5)
    assert stats.t_cdf(-1.3, 4) == pytest.approx(1 - stats.t_cdf(1.3, 4), rel=1e-12)
    assert stats.t_cdf(stats.t_quantile(0.9, 5), 5) == pytest.approx(0.9, rel=1e-10)
    assert stats.t_cdf(2.0, 1) == pytest.approx(0.5 + math.atan(2.0) / math.pi, rel=1e-10)
    with pytest.raises(ValueError, match="0 < p < 1"):
        stats.t_quantile(1.0, 3)


def test_failed_routes_excluded_but_counted():
    bad = RouteResult.failure(town="TownA", route=2, seed=0, method="SEMI",
                              reason="policy produced NaN action")
    a = aggregate_town(A + [bad])
    assert (a.n_tests, a.n_failed) == (3, 1)
    assert a.weighted["similarity"] == pytest.approx(87.5)
    assert a.plain["similarity"].n == 2
    assert a.failures == [{"town": "TownA", "route": 2, "seed": 0,
                           "reason": "policy produced NaN action"}]
    only_bad = aggregate_town([bad])
    assert math.isnan(only_bad.weighted["collision_rate"]) and only_bad.plain["timesteps"].n == 0
    with pytest.raises(ValueError, match="reason"):
        RouteResult.failure(town="T", route=0, seed=0, method="m", reason="")


def test_round_trip_json_with_nan():
    bad = RouteResult.failure(town="T", route=1, seed=2, method="m", reason="boom")
    for r in (A[0], bad):
        d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
        back = RouteResult.from_dict(d)
        assert back.key == r.key and back.failed == r.failed
        assert np.array_equal([back.similarity], [r.similarity], equal_nan=True)
    with pytest.raises(ValueError, match="unknown RouteResult fields"):
        RouteResult.from_dict({**A[0].to_dict(), "bogus": 1})


def test_aggregate_bad_input():
    with pytest.raises(ValueError, match="empty"):
        aggregate_total([])
    with pytest.raises(ValueError, match="one method"):
        aggregate_total(A + [_rr("TownA", 5, 1, 0.0, 1.0, 1.0, method="CNN")])
    with pytest.raises(ValueError, match="one town"):
        aggregate_town(A + B)
    with pytest.raises(ValueError, match="duplicate"):
        aggregate_town(A + A[:1])
    with pytest.raises(ValueError, match="unknown metric"):
        metric_values(A, "speed")
    with pytest.raises(ValueError, match="reserved"):
        aggregate_all([_rr("Total", 0, 1, 0.0, 1.0, 1.0)])
