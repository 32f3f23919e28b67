"""The env's faster code paths (session 27: traffic, BEV) give the states of the code they replaced, bit for bit.

Why: datasets, committed results and the golden smoke run all come from these simulations; a
speed-up that moved one float would silently make every recorded number irreproducible.
``benchmarks/bench_sim.py`` keeps the previous code as the reference and patches it in.
"""

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_sim  # noqa: E402

from semi_torchrl.envs.prediction import (  # noqa: E402
    BODY_OFFSETS,
    BODY_RADIUS,
    _sqrt_threshold,
    conflict_in_window,
)


@pytest.mark.parametrize("town,policy", [("central", None), ("grid", None), ("central", "floor"),
                                         ("rural", "confounded")])
def test_faster_env_code_gives_the_same_states(town, policy):
    """The expert's drive; full throttle with a jerk of the wheel every 9 steps (it ends in a crash
    or off the road: the collision and crash paths run); the confounded BEV (brake light)."""
    def floor_it():
        k = iter(range(10**6))
        return lambda obs: np.array([1.0, 0.0, 0.4 if next(k) % 9 == 4 else 0.0], np.float32)

    conf = policy == "confounded"
    with bench_sim.previous_code():
        before = bench_sim.drive(town, 1, 40, floor_it() if policy == "floor" else None, conf)
    after = bench_sim.drive(town, 1, 40, floor_it() if policy == "floor" else None, conf)
    assert before["steps"] == after["steps"]
    assert before["hash"] == after["hash"]
    if policy == "floor":
        assert after["steps"] < 40  # it did end the test early


def test_conflict_in_window_equals_the_full_definition():
    rng = np.random.default_rng(0)
    times = np.arange(0.2, 4.0, 0.2)
    limit = 2 * BODY_RADIUS + 0.3
    for trial in range(300):
        batch = () if trial % 3 == 0 else (int(rng.integers(1, 6)),)
        p1 = rng.uniform(-8, 8, batch + (len(times), 2))
        p2 = rng.uniform(-8, 8, batch + (len(times), 2))
        h1 = rng.uniform(-np.pi, np.pi, batch + (len(times),))
        h2 = rng.uniform(-np.pi, np.pi, batch + (len(times),))
        if trial % 5 == 1:  # bodies exactly `limit` apart, centre to centre, at one time pair
            h1[...] = h2[...] = 0.0
            p2[..., 3, :] = p1[..., 3, :] + np.array([limit + 2 * BODY_OFFSETS.max(), 0.0])
        window = float(rng.choice([0.0, 1.0, 1.5]))
        margin = float(rng.choice([0.0, 0.3]))
        want = bench_sim.previous_conflict_in_window(p1, h1, p2, h2, times, window, margin)
        got = conflict_in_window(p1, h1, p2, h2, times, window, margin)
        assert got.shape == want.shape and (got == want).all(), trial


@pytest.mark.parametrize("limit", [2.5, 2.2, 3.0, 0.1, 7.7, 1e-3])
def test_sqrt_threshold_splits_the_floats_exactly(limit):
    s = _sqrt_threshold(limit)
    assert np.sqrt(s) >= limit and np.sqrt(np.nextafter(s, 0.0)) < limit


def test_exact_lanes_give_highway_env_coordinates_to_the_bit():
    """``envs/exact_lanes.py``'s coordinates are highway-env's, bit for bit and of the same type,
    on random lanes and points (clockwise and counter-clockwise arcs, sines, straights)."""
    from highway_env.road.lane import CircularLane, SineLane, StraightLane

    from semi_torchrl.envs.exact_lanes import ExactCircularLane, ExactSineLane, ExactStraightLane

    rng = np.random.default_rng(0)
    for k in range(60):
        a, b, c = rng.normal(0, 200, (3, 2))
        r, (ph0, ph1), cw = rng.uniform(3, 60), rng.uniform(-4, 4, 2), bool(k % 2)
        pairs = [(StraightLane(a, b), ExactStraightLane(a, b)),
                 (SineLane(a, b, 1.3, 0.07, -np.pi / 2), ExactSineLane(a, b, 1.3, 0.07, -np.pi / 2)),
                 (CircularLane(c, r, ph0, ph1, clockwise=cw), ExactCircularLane(c, r, ph0, ph1, clockwise=cw))]
        for old, new in pairs:
            for p in rng.normal(0, 250, (40, 2)):
                want, got = old.local_coordinates(p), new.local_coordinates(p)
                assert [type(v) for v in got] == [type(v) for v in want]
                assert [np.float64(v).tobytes() for v in got] == [np.float64(v).tobytes() for v in want]
