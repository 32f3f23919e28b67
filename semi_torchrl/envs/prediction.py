"""Where cars will be: constant-speed predictions along planned lanes, car bodies, conflicts, priorities.

Shared by the traffic (``envs/traffic.py``: ``RegulatedRoad``'s conflict checks) and the expert
(``envs/expert.py``: yielding), so both judge a junction the same way. highway-env predicts a
car by deep-copying and integrating it, and compares centres at equal times; here predictions
follow the car's planned lanes (straight lines cross on every bend and roundabout), bodies are
three discs (centre distances miss a car crossing at right angles), and a conflict has a time
window (a car passing the crossing a moment after us is still a conflict).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from highway_env.road.lane import AbstractLane

from semi_torchrl.envs.bev import lane_points


def along_lanes(lanes: list[AbstractLane], s0: float, dist: np.ndarray) -> np.ndarray:
    """World points ``dist`` metres ahead of ``s0`` on the first lane, continuing along ``lanes``
    (and straight on past the last one), ``[T, 2]``."""
    out = np.empty((len(dist), 2))
    rem = np.asarray(dist, float) + s0
    todo = np.ones(len(dist), bool)
    for lane in lanes:
        m = todo & (rem <= lane.length)
        if m.any():
            out[m] = lane_points(lane, rem[m], np.zeros(int(m.sum())))
        todo &= ~m
        rem = np.where(todo, rem - lane.length, rem)
        if not todo.any():
            return out
    last = lanes[-1]
    end, h = last.position(last.length, 0.0), last.heading_at(last.length)
    out[todo] = end + rem[todo, None] * np.array([np.cos(h), np.sin(h)])
    return out


BODY_OFFSETS = np.array([-1.6, 0.0, 1.6])  # m along a 5 m car: three discs of radius BODY_RADIUS
BODY_RADIUS = 1.1  # a 2 m wide car; oncoming cars on 3 m lanes pass 3 m apart


def body_discs(pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Centres of the three discs covering a car at ``pos [..., 2]`` / ``heading [...]``: ``[..., 3, 2]``."""
    d = np.stack([np.cos(heading), np.sin(heading)], -1)
    return pos[..., None, :] + BODY_OFFSETS[:, None] * d[..., None, :]


def conflict_in_window(
    p1: np.ndarray, h1: np.ndarray, p2: np.ndarray, h2: np.ndarray, times: np.ndarray, window: float, margin: float = 0.3
) -> np.ndarray:
    """Per time of car 1 (``[..., T]``): do the bodies come within ``margin`` m with car 2 at any
    time within ±``window`` s? Same-time checks miss the car that passes the crossing a moment
    after us; a time buffer is what gap acceptance means. Bodies, not centres: centre distances
    either miss a car crossing at right angles (centres 3.5 m apart while the bodies overlap) or
    flag oncoming cars passing 3 m aside on a narrow road."""
    # Computed only for the time pairs within the window ([..., K] with K ≈ T·(2·window/step + 1)
    # instead of [..., T, T]) and with squared distances, 7x faster on a busy junction than the
    # full [..., T, T, 3, 3] array of norms it replaces (benchmarks/results/bench_sim.md;
    # tests/test_traffic_exact.py checks this against that definition) and the same to the bit:
    # the squares are the ones ``np.linalg.norm`` sums (x² + y²), and ``sqrt(s) < limit`` holds
    # exactly when ``s < _sqrt_threshold(limit)``.
    a, b = body_discs(p1, h1), body_discs(p2, h2)  # [..., T, 3, 2]
    t1, t2, starts = _window_pairs(tuple(np.asarray(times, float).tolist()), float(window))
    if not len(t1):
        return np.zeros(a.shape[:-2], bool)
    pa, pb = a[..., t1, :, None, :], b[..., t2, None, :, :]  # [..., K, 3, 1, 2], [..., K, 1, 3, 2]
    dx, dy = pa[..., 0] - pb[..., 0], pa[..., 1] - pb[..., 1]  # [..., K, 3, 3]
    close = (dx * dx + dy * dy < _sqrt_threshold(2 * BODY_RADIUS + margin)).any(axis=(-1, -2))
    return np.logical_or.reduceat(close, starts, axis=-1)  # [..., T]: any t2 per t1


@lru_cache(maxsize=16)
def _window_pairs(times: tuple[float, ...], window: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index pairs (t1, t2) with ``|times[t1] - times[t2]| <= window``, grouped by t1, and where
    each t1's group starts (every t1 pairs with itself, so no group is empty)."""
    t = np.array(times)
    t1, t2 = np.nonzero(np.abs(t[:, None] - t[None, :]) <= window + 1e-9)
    return t1, t2, np.searchsorted(t1, np.arange(len(t)))


@lru_cache(maxsize=16)
def _sqrt_threshold(limit: float) -> np.float64:
    """The least float ``s`` with ``np.sqrt(s) >= limit``. A correctly rounded square root is
    monotone, so for every float ``s >= 0``: ``np.sqrt(s) < limit`` iff ``s < _sqrt_threshold(limit)``."""
    s = np.float64(limit) * np.float64(limit)
    while np.sqrt(s) >= limit:
        s = np.nextafter(s, 0.0)
    while np.sqrt(s) < limit:
        s = np.nextafter(s, np.inf)
    return s


def headings_of(points: np.ndarray, first: float) -> np.ndarray:
    """Heading of each point of a path ``[T, 2]`` from its neighbours (``first`` at the start)."""
    d = np.diff(points, axis=0, prepend=points[:1])
    h = np.arctan2(d[:, 1], d[:, 0])
    small = np.hypot(d[:, 0], d[:, 1]) < 1e-6
    h[0] = first if small[0] else h[0]
    for k in np.nonzero(small)[0]:
        if k > 0:
            h[k] = h[k - 1]
    return h


def in_junction(v) -> bool:
    """Whether a vehicle is on a lane inside a junction or a roundabout."""
    return bool(getattr(v.lane, "junction", False))


def junction_priority(v) -> int:
    """The priority of the next junction lane a vehicle will drive (its current one inside a junction).

    highway-env's ``RegulatedRoad`` compares the *current* lanes' priorities, which says nothing
    while both cars still approach on ordinary roads; the junction lane ahead is what counts.
    """
    for lane in getattr(v, "planned", None) or [v.lane]:
        if getattr(lane, "junction", False):
            return int(lane.priority)
    return int(v.lane.priority)


class _Predict:
    """Mixin: constant-speed prediction *along the planned lanes* (``self.planned``).

    highway-env predicts by deep-copying and integrating the vehicle; straight lines (the cheap
    alternative) cross on every bend and roundabout and make oncoming cars "conflict".
    """

    planned: list[AbstractLane]

    def predict_positions(self, times: np.ndarray) -> np.ndarray:
        lanes = getattr(self, "planned", None) or [self.lane]
        s0 = float(np.clip(lanes[0].local_coordinates(self.position)[0], 0.0, lanes[0].length))
        return along_lanes(lanes, s0, max(self.speed, 0.0) * np.asarray(times, float))

    def predict_poses(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions ``[T, 2]``, headings ``[T]``) at ``times`` along the planned lanes."""
        pos = self.predict_positions(times)
        return pos, headings_of(np.concatenate([self.position[None], pos]), self.heading)[1:]

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        pos, h = self.predict_poses(times)
        return list(pos), list(h)
