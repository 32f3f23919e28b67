"""Traffic for the town maps: highway-env's IDM/MOBIL vehicles on a ``RegulatedRoad``, kept around the ego.

highway-env's traffic is used as it is (IDM longitudinal control, MOBIL lane changes, random
turns at junctions, ``RegulatedRoad`` priorities), with four changes that make a 2500-frame
test on a city-sized map affordable and fair (measured on a 2×2 grid of highway-env's own
4-way junctions, 80 lanes, 600 steps, before this module existed):

* **Local lane search.** Every vehicle re-finds its lane on every simulation step with
  ``RoadNetwork.get_closest_lane_index``, a scan over *every* lane of the map (58 % of a step
  with 20 vehicles, growing with the map). :class:`LaneLocator` searches the lanes leaving the
  vehicle's current from-node and to-node only, and falls back to the full scan when the
  vehicle is off them (69 → 211 steps/s at 10 vehicles on the prototype).
* **Cheap conflict checks.** ``RegulatedRoad.enforce_road_rules`` predicts every *pair* of
  vehicles by deep-copying and integrating them. :class:`TownRoad` keeps its rules
  (priorities, the vehicle behind yields) but pre-filters pairs by distance and predicts with
  constant-velocity straight lines, vectorised.
* **Crashed traffic is cleared.** IDM traffic at unsignalised junctions does crash into itself
  (0/16/40 crashes in 120 s at 10/20/30 vehicles); a crash between two traffic vehicles removes
  both at once, so it never blocks or counts against the ego.
* **Traffic lives around the ego.** :class:`TrafficManager` keeps a constant number of
  vehicles within a radius of the ego (spawned out of view, on road lanes, never overlapping
  another vehicle, which makes highway-env's polygon test raise a ``TypeError``), so a step
  costs the same at frame 2400 as at frame 100 on any map size.

Vehicles also read their target speed from the lane's speed limit (urban 30–50 km/h), slowing
for a lower limit ahead (junction connectors are limited by their curvature).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from semi_torchrl.envs.bev import lane_points
from semi_torchrl.envs.blocks import is_road
from semi_torchrl.envs.town_map import TownMap

LaneIndex = tuple[str, str, int]


class LaneLocator:
    """Closest-lane queries restricted to a vehicle's neighbourhood of the lane graph."""

    def __init__(self, tmap: TownMap) -> None:
        g = tmap.network.graph
        self.network = tmap.network
        self._near: dict[tuple[str, str], list[tuple[LaneIndex, AbstractLane]]] = {}
        for a, tos in g.items():
            for b in tos:
                cand = [((a, c, i), lane) for c, ls in g[a].items() for i, lane in enumerate(ls)]
                cand += [((b, c, i), lane) for c, ls in g.get(b, {}).items() for i, lane in enumerate(ls)]
                self._near[(a, b)] = cand
        self.prev: dict[str, list[str]] = {}
        for a, tos in g.items():
            for b in tos:
                self.prev.setdefault(a, [])
                self.prev.setdefault(b, []).append(a)

    def closest(self, position: np.ndarray, heading: float | None, current: LaneIndex | None) -> LaneIndex:
        if current is not None and current[:2] in self._near:
            best, best_d, best_lane = None, np.inf, None
            for idx, lane in self._near[current[:2]]:
                d = lane.distance_with_heading(position, heading)
                if d < best_d:
                    best, best_d, best_lane = idx, d, lane
            if best_lane is not None and best_lane.distance(position) <= best_lane.width_at(0):
                return best
        return self.network.get_closest_lane_index(position, heading)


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


def bodies_conflict(p1: np.ndarray, h1: np.ndarray, p2: np.ndarray, h2: np.ndarray, margin: float = 0.3) -> np.ndarray:
    """Whether two cars' bodies come within ``margin`` m, per leading index (``[..., 2]`` poses).

    Centre distances alone either miss a car crossing at right angles (centres 3.5 m apart
    while the bodies overlap) or flag oncoming cars passing 3 m aside on a narrow road.
    """
    a, b = body_discs(p1, h1), body_discs(p2, h2)
    d = np.linalg.norm(a[..., :, None, :] - b[..., None, :, :], axis=-1)
    return (d < 2 * BODY_RADIUS + margin).any(axis=(-1, -2))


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


class _LocalLane:
    """Mixin: find the lane locally (see :class:`LaneLocator`)."""

    locator: LaneLocator

    def on_state_update(self) -> None:
        if self.road:
            current = getattr(self, "lane_index", None)
            self.lane_index = self.locator.closest(self.position, self.heading, current)
            self.lane = self.road.network.get_lane(self.lane_index)


class TrafficVehicle(_Predict, _LocalLane, IDMVehicle):
    """highway-env's IDM/MOBIL vehicle with local lane search, speed limits, a next road chosen in
    advance (so its prediction knows where it turns) and lane-following predictions."""

    MIN_SPEED = 0.0  # IDM under a yield order would otherwise roll backwards

    def __init__(self, road, position, heading=0.0, speed=0.0, locator: LaneLocator | None = None, **kw) -> None:
        self.locator = locator
        self.speed_factor = 1.0
        self.next_road: tuple[str, str] | None = None
        super().__init__(road, position, heading, speed, **kw)

    def _plan(self) -> None:
        g = self.road.network.graph
        a, b, i = self.target_lane_index
        valid = [c for c in g[b] if len(g[b][c]) > i] or list(g[b])  # turns our lane can take
        if self.next_road is None or self.next_road[0] != b or self.next_road[1] not in valid:
            self.next_road = (b, valid[int(self.road.np_random.integers(len(valid)))])
        lanes = g[self.next_road[0]][self.next_road[1]]
        self.planned = [g[a][b][i], lanes[min(i, len(lanes) - 1)]]

    def follow_road(self) -> None:
        net = self.road.network
        if net.get_lane(self.target_lane_index).after_end(self.position):
            lanes = net.graph[self.next_road[0]][self.next_road[1]]
            self.target_lane_index = (*self.next_road, min(self.target_lane_index[2], len(lanes) - 1))
        self._plan()

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)

    def change_lane_policy(self) -> None:
        if is_road(self.lane_index):  # no lane changes inside junctions and rings
            super().change_lane_policy()

    def act(self, action=None) -> None:
        if self.next_road is None:
            self._plan()
        if not getattr(self, "is_yielding", False):
            limit = self.lane.speed_limit
            lane = self.road.network.get_lane(self.target_lane_index)
            s = lane.local_coordinates(self.position)[0]
            if lane.length - s < 20.0:  # slow down for the next lane's (lower) limit in time
                nxt = self.road.network.graph.get(self.target_lane_index[1], {})
                limit = min([limit] + [ls[0].speed_limit for ls in nxt.values()])
            self.target_speed = self.speed_factor * min(limit, lane.speed_limit)
        super().act(action)


class TownRoad(RegulatedRoad):
    """``RegulatedRoad`` with distance-filtered, vectorised straight-line conflict checks."""

    CONFLICT_HORIZON, CONFLICT_STEP = 3.0, 0.1

    def __init__(self, network, np_random, locator: LaneLocator) -> None:
        super().__init__(network=network, vehicles=[], np_random=np_random, record_history=False)
        self.locator = locator

    def enforce_road_rules(self) -> None:
        vs = self.vehicles
        for v in vs:
            if getattr(v, "is_yielding", False):
                v.target_speed = v.lane.speed_limit * getattr(v, "speed_factor", 1.0)
                v.is_yielding = False
        if len(vs) < 2:
            return
        pos = np.array([v.position for v in vs])
        t = np.arange(self.CONFLICT_STEP, self.CONFLICT_HORIZON, self.CONFLICT_STEP)
        reach = np.array([max(v.speed, 0.0) for v in vs]) * self.CONFLICT_HORIZON + 6.0
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        h = np.array([v.heading for v in vs])
        dh = np.abs((h[:, None] - h[None] + np.pi) % (2 * np.pi) - np.pi)
        # Cars heading the same way (following, side by side) are IDM's and MOBIL's business:
        # a priority rule between them stops the leader for its follower.
        ii, jj = np.nonzero(np.triu((d < reach[:, None] + reach[None, :]) & (dh > np.radians(20)), 1))
        if not len(ii):
            return
        preds: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for k in set(ii.tolist()) | set(jj.tolist()):
            v = vs[k]
            preds[k] = v.predict_poses(t) if hasattr(v, "predict_poses") else (
                v.position[None] + max(v.speed, 0.0) * t[:, None] * v.direction[None], np.full(len(t), v.heading))
        p1 = np.stack([preds[int(i)][0] for i in ii])
        h1 = np.stack([preds[int(i)][1] for i in ii])
        p2 = np.stack([preds[int(j)][0] for j in jj])
        h2 = np.stack([preds[int(j)][1] for j in jj])
        hit = bodies_conflict(p1, h1, p2, h2).any(1)
        for i, j in zip(ii[hit], jj[hit], strict=True):
            y = self.respect_priorities(vs[i], vs[j])
            other = vs[j] if y is vs[i] else vs[i]
            if not is_road(y.lane_index) and (y.speed < 1.0 or not isinstance(y, ControlledVehicle)):
                # A car already inside the junction (and stopped, or the ego, which no rule can
                # stop) is let out: nobody drives into a car standing in their path.
                y = other
            if isinstance(y, ControlledVehicle):
                y.target_speed = 0.0
                y.is_yielding = True

    @staticmethod
    def respect_priorities(v1, v2):
        """The car to give way: lower junction priority, else the one further from the conflict."""
        p1, p2 = junction_priority(v1), junction_priority(v2)
        if p1 != p2:
            return v2 if p1 > p2 else v1
        return v1 if v1.front_distance_to(v2) > v2.front_distance_to(v1) else v2

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """Leader/follower on a lane *and* the lanes just before/after it (junction crossings).

        highway-env tests every vehicle geometrically against every searched lane; here only
        vehicles whose current or target lane lies on one of the searched roads are tested.
        """
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        net = self.network
        lane = net.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        a, b, i = lane_index
        # Roads sharing our start (diverging) or our end (merging) overlap our lane near there.
        offsets = {(a, c): (lane, 0.0) for c in net.graph[a]}
        offsets.update({(p, b): (lane, 0.0) for p in self.locator.prev.get(b, [])})
        for c, ls in net.graph.get(b, {}).items():
            offsets[(b, c)] = (ls[min(i, len(ls) - 1)], lane.length)
        for p in self.locator.prev.get(a, []):
            ls = net.graph[p][a]
            prev = ls[min(i, len(ls) - 1)]
            offsets[(p, a)] = (prev, -prev.length)
        s_front = s_rear = None
        v_front = v_rear = None
        for v in self.vehicles:
            if v is vehicle:
                continue
            roads = {v.lane_index[:2], getattr(v, "target_lane_index", v.lane_index)[:2]}
            for road in roads:
                if road not in offsets:
                    continue
                search, off = offsets[road]
                s_v, lat_v = search.local_coordinates(v.position)
                if not search.on_lane(v.position, s_v, lat_v, margin=1):
                    continue
                s_v += off
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, v
                break
        return v_front, v_rear


class TrafficManager:
    """Keeps ``count`` traffic vehicles within ``radius`` of the ego; removes crashed traffic."""

    STUCK_AFTER_S = 20.0

    def __init__(self, tmap: TownMap, road: TownRoad, count: int, radius: float = 110.0) -> None:
        self.tmap, self.road, self.count, self.radius = tmap, road, int(count), float(radius)
        self.spawn_min = 70.0  # out of the BEV's view
        self.traffic_crashes = self.traffic_stuck = 0

    def _free(self, p: np.ndarray, clearance: float) -> bool:
        return all(np.linalg.norm(v.position - p) > clearance for v in self.road.vehicles)

    def spawn(self, ego_pos: np.ndarray, rng: np.random.Generator, lo: float, hi: float, n: int) -> None:
        d = np.linalg.norm(self.tmap.spawn_points - ego_pos, axis=1)
        cand = np.nonzero((d >= lo) & (d <= hi))[0]
        rng.shuffle(cand)
        for k in cand:
            if n <= 0:
                break
            p = self.tmap.spawn_points[k]
            if not self._free(p, 12.0):
                continue
            a, b, i, s = self.tmap.spawn_index[k]
            lane = self.tmap.network.graph[a][b][i]
            factor = float(rng.uniform(0.75, 1.0))
            v = TrafficVehicle(
                self.road, lane.position(s, 0.0), lane.heading_at(s), factor * lane.speed_limit,
                locator=self.road.locator, target_lane_index=(a, b, i),
            )
            v.speed_factor = factor
            v.lane_index, v.lane = (a, b, i), lane
            self.road.vehicles.append(v)
            n -= 1

    def populate(self, ego, rng: np.random.Generator) -> None:
        """Initial traffic at reset, anywhere in the radius but not on top of the ego."""
        self.spawn(ego.position, rng, 15.0, self.radius, self.count)

    def maintain(self, ego, rng: np.random.Generator, dt: float) -> None:
        """After a step: clear crashed, gridlocked and far traffic, top up to ``count`` out of view.

        IDM queues can lock up for good (a ring full of cars each waiting for the next, since
        highway-env's IDM wants 10 m centre to centre); like CARLA's traffic manager, a traffic
        vehicle standing still for ``STUCK_AFTER_S`` is removed.
        """
        keep = []
        for v in self.road.vehicles:
            if v is not ego:
                v.still_for = getattr(v, "still_for", 0.0) + dt if v.speed < 0.3 else 0.0
            if v is ego:
                keep.append(v)
            elif v.crashed and not ego.crashed:
                self.traffic_crashes += 1
            elif v.still_for >= self.STUCK_AFTER_S:
                self.traffic_stuck += 1
            elif np.linalg.norm(v.position - ego.position) <= self.radius + 20.0:
                keep.append(v)
        self.road.vehicles = keep
        missing = self.count - (len(keep) - 1)
        if missing > 0:
            self.spawn(ego.position, rng, self.spawn_min, self.radius, missing)
