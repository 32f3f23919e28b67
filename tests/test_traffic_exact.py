"""The env's faster code paths (traffic, BEV) give the states of the code they replaced, bit for bit.

Why: datasets, committed results and the golden smoke run all come from these simulations; a
speed-up that moved one float would silently make every recorded number irreproducible.

The drives are pinned by the hash of every observation and crash flag, recorded when the
faster code and the code it replaced (highway-env's own IDM, lane and road methods, the full
conflict test, the BEV before its speed-ups, patched in side by side) gave the same hash on
all four; the simulation is numpy float64, whose bits the golden smoke run's dataset hash shows
to be the same on AVX2 and AVX512 hosts. The conflict test is checked against its definition,
the lanes against highway-env's own classes.
"""

import hashlib
from collections.abc import Callable

import numpy as np
import pytest

from semi_torchrl.envs.driving_env import DrivingEnv
from semi_torchrl.envs.prediction import (
    BODY_OFFSETS,
    BODY_RADIUS,
    _sqrt_threshold,
    body_discs,
    conflict_in_window,
)

# (town, policy) -> (steps, sha256 of the drive); see the module docstring for how recorded
DRIVES = {
    ("central", None): (40, "648b80ec409d655af047c2b520298938510d6f3bb8c2323989957e785793cb39"),
    ("grid", None): (40, "1b8b8ea23335e599453617b483de1e7d6f8e280af0cab7268790883dd2392e54"),
    ("central", "floor"): (20, "9e9d2f79387c7652c17ff9f90a8b20dad81702c7df81d87e9394c4f6b9b06810"),
    ("rural", "confounded"): (40, "1564f508e50c4be489b96817b7da413ebaf5fd4c4f2c581ec66fd27af56db44e"),
}


def drive(town: str, seed: int, steps: int, policy: Callable[[dict], np.ndarray] | None = None,
          confounded: bool = False) -> tuple[int, str]:
    """The expert (or ``policy(obs)``) drives route ``seed``: the steps driven and a hash of
    every observation and of every car's crash flag after each step."""
    env = DrivingEnv(town, expert=True, max_steps=steps, confounded=confounded)
    obs, _ = env.reset(seed=seed)
    h, n = hashlib.sha256(), 0
    while True:
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        obs, _, term, trunc, _ = env.step(obs["expert_action"] if policy is None else policy(obs))
        h.update(bytes(int(v.crashed) for v in env.sim.road.vehicles))
        n += 1
        if term or trunc:
            break
    env.close()
    return n, h.hexdigest()


def full_conflict_in_window(p1, h1, p2, h2, times, window, margin=0.3):
    """``conflict_in_window`` by its definition: every disc pair at every time pair, then the
    time pairs within ``window``."""
    a, b = body_discs(p1, h1), body_discs(p2, h2)
    d = np.linalg.norm(a[..., :, None, :, None, :] - b[..., None, :, None, :, :], axis=-1)
    close = (d < 2 * BODY_RADIUS + margin).any(axis=(-1, -2))
    near_t = np.abs(times[:, None] - times[None, :]) <= window + 1e-9
    return (close & near_t).any(-1)


@pytest.mark.parametrize("town,policy", [("central", None), ("grid", None), ("central", "floor"),
                                         ("rural", "confounded")])
def test_faster_env_code_gives_the_same_states(town, policy):
    """The expert's drive; full throttle with a jerk of the wheel every 9 steps (it ends in a crash
    or off the road: the collision and crash paths run); the confounded BEV (brake light)."""
    def floor_it():
        k = iter(range(10**6))
        return lambda obs: np.array([1.0, 0.0, 0.4 if next(k) % 9 == 4 else 0.0], np.float32)

    steps, digest = drive(town, 1, 40, floor_it() if policy == "floor" else None, policy == "confounded")
    assert (steps, digest) == DRIVES[town, policy]
    if policy == "floor":
        assert steps < 40  # it did end the test early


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
        want = full_conflict_in_window(p1, h1, p2, h2, times, window, margin)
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
