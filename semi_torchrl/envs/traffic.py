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

from semi_torchrl.envs.blocks import is_road
from semi_torchrl.envs.exact_control import ExactClipIDM
from semi_torchrl.envs.prediction import (
    BODY_RADIUS,
    _Predict,
    along_lanes,
    body_discs,
    conflict_in_window,
    in_junction,
    junction_priority,
)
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
                # the lanes leaving our from-node, our to-node, and every node one step past our
                # from-node (a turn's arc after its straight stub starts at such a mid node)
                froms = {a, b} | set(g[a])
                cand = [((f, c, i), lane) for f in froms for c, ls in g.get(f, {}).items() for i, lane in enumerate(ls)]
                self._near[(a, b)] = cand
        # Which lane of each following road continues each lane (by where it starts).
        self.serves: dict[LaneIndex, dict[tuple[str, str], int]] = {}
        for a, tos in g.items():
            for b, lanes in tos.items():
                for i, lane in enumerate(lanes):
                    end = lane.position(lane.length, 0.0)
                    nxt = {}
                    for c, ls in g.get(b, {}).items():
                        gaps = [float(np.linalg.norm(n.position(0.0, 0.0) - end)) for n in ls]
                        j = int(np.argmin(gaps))
                        if gaps[j] < 1.0:
                            nxt[(b, c)] = j
                    self.serves[(a, b, i)] = nxt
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


class _LocalLane:
    """Mixin: find the lane locally (see :class:`LaneLocator`)."""

    locator: LaneLocator

    def on_state_update(self) -> None:
        if self.road:
            current = getattr(self, "lane_index", None)
            self.lane_index = self.locator.closest(self.position, self.heading, current)
            self.lane = self.road.network.get_lane(self.lane_index)


class TrafficVehicle(_Predict, _LocalLane, ExactClipIDM, IDMVehicle):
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
        serves = self.locator.serves[(a, b, i)]
        valid = sorted(serves) or [(b, c) for c in g[b]]  # the turns our lane can take
        if self.next_road is None or self.next_road not in valid:
            self.next_road = valid[int(self.road.np_random.integers(len(valid)))]
        lanes = g[self.next_road[0]][self.next_road[1]]
        self.planned = [g[a][b][i], lanes[serves.get(self.next_road, min(i, len(lanes) - 1))]]

    def follow_road(self) -> None:
        net = self.road.network
        if net.get_lane(self.target_lane_index).after_end(self.position):
            lanes = net.graph[self.next_road[0]][self.next_road[1]]
            j = self.locator.serves[self.target_lane_index].get(self.next_road, min(self.target_lane_index[2], len(lanes) - 1))
            self.target_lane_index = (*self.next_road, j)
        self._plan()

    def change_lane_policy(self) -> None:
        if not is_road(self.lane_index):  # no lane changes inside junctions and rings
            return
        super().change_lane_policy()
        a, b, i = self.target_lane_index
        if self.target_lane_index != self.lane_index and not self.locator.serves.get((a, b, i)):
            self.target_lane_index = self.lane_index  # that lane turns nowhere we can go

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)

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
        if self.crashed or not self.planned:
            return
        lane0 = self.planned[0]
        s0 = float(np.clip(lane0.local_coordinates(self.position)[0], 0.0, lane0.length))
        if getattr(lane0, "junction", False) or lane0.length - s0 < 15.0:
            gap = self._gap_in_path(lane0, s0)
            if gap is not None:  # brake for any car standing in our path through the junction
                v = max(self.speed, 0.0)
                s_star = 2.0 + v * 1.0
                acc = 3.0 * (1.0 - (s_star / max(gap, 0.3)) ** 2)
                self.action["acceleration"] = float(np.clip(min(self.action["acceleration"], acc), -self.ACC_MAX, self.ACC_MAX))

    def _gap_in_path(self, lane0, s0: float) -> float | None:
        """Gap (m) to the nearest body within ~2 m of our path over the next 15 m, or None.

        highway-env's IDM only sees cars on our lane and the lanes just before/after it; in a
        junction the car to avoid is often on a crossing lane, standing still.
        """
        vs = self.road.vehicles
        box = np.abs(np.array([v.position for v in vs]) - self.position).max(1) < 20.0  # one test for all
        near = [v for v, b in zip(vs, box, strict=True) if b and v is not self]
        if not near:
            return None
        ahead = along_lanes(self.planned, s0, np.arange(1.0, 16.0))
        # All near bodies at once: the numbers of one car at a time (elementwise ufuncs).
        discs = body_discs(np.array([v.position for v in near]), np.array([v.heading for v in near], float))
        d = np.linalg.norm(ahead[:, None, None] - discs[None], axis=-1).min(2)  # [15, n]
        hit = d < 2.2
        if not hit.any():
            return None
        first = hit.argmax(0)[hit.any(0)]  # the first path point each hit car is on
        return float(first.min() + 1.0) - self.LENGTH / 2 - BODY_RADIUS


class TownRoad(RegulatedRoad):
    """``RegulatedRoad`` with distance-filtered, vectorised straight-line conflict checks."""

    CONFLICT_HORIZON, CONFLICT_STEP, CONFLICT_WINDOW = 4.0, 0.2, 1.0
    VECTORISE_FROM = 6  # vehicles; below, Road.step's pair loop is cheaper than building arrays

    def __init__(self, network, np_random, locator: LaneLocator) -> None:
        super().__init__(network=network, vehicles=[], np_random=np_random, record_history=False)
        self.locator = locator
        self._offsets: dict[LaneIndex, dict[tuple[str, str], tuple[AbstractLane, float]]] = {}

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
        hit = conflict_in_window(p1, h1, p2, h2, t, self.CONFLICT_WINDOW).any(1)
        for i, j in zip(ii[hit], jj[hit], strict=True):
            y = self.respect_priorities(vs[i], vs[j])
            other = vs[j] if y is vs[i] else vs[i]
            y_in, other_in = in_junction(y), in_junction(other)
            if (y_in and not other_in) or (y_in and other_in and not isinstance(y, ControlledVehicle)):
                # First in, first out: a car already inside the junction is let out by one still
                # approaching; and nobody drives into the ego inside a junction (no rule stops it).
                y = other
            if isinstance(y, ControlledVehicle):
                y.target_speed = 0.0
                y.is_yielding = True

    def step(self, dt: float) -> None:
        """``RegulatedRoad.step`` and ``Road.step``, the collision pairs pre-filtered at once.

        ``Road.step`` calls ``handle_collisions`` for every pair (n²/2 Python calls), and each call
        first rejects, without side effects, a pair further apart than ``(diagonal_i + diagonal_j)
        / 2 + speed_i * dt``. That test on all pairs at once, with a 1e-6 m allowance, keeps every
        pair highway-env keeps, in its order; the states are the same to the bit
        (``tests/test_traffic_exact.py``)."""
        vs = self.vehicles  # neither the rules nor the vehicles' steps add or remove one
        if len(vs) < self.VECTORISE_FROM or self.objects:
            return super().step(dt)  # highway-env's own pair loop
        self.steps += 1
        if self.steps % int(1 / dt / self.REGULATION_FREQUENCY) == 0:
            self.enforce_road_rules()
        for vehicle in vs:
            vehicle.step(dt)
        pos = np.array([v.position for v in vs], dtype=float)
        diag = np.array([v.diagonal for v in vs], dtype=float)
        reach = (diag[:, None] + diag[None, :]) / 2 + np.array([v.speed for v in vs], dtype=float)[:, None] * dt
        far = np.linalg.norm(pos[:, None] - pos[None], axis=-1) > reach + 1e-6  # NaN is never far
        for i, j in zip(*np.nonzero(np.triu(~far, 1)), strict=True):  # row-major: Road.step's order
            vs[i].handle_collisions(vs[j], dt)

    @staticmethod
    def respect_priorities(v1, v2):
        """The car to give way: lower junction priority, else the one further from the conflict."""
        p1, p2 = junction_priority(v1), junction_priority(v2)
        if p1 != p2:
            return v2 if p1 > p2 else v1
        return v1 if v1.front_distance_to(v2) > v2.front_distance_to(v1) else v2

    def _search_offsets(self, lane_index: LaneIndex) -> dict[tuple[str, str], tuple[AbstractLane, float]]:
        """The roads searched from a lane, each with its lane to project on and offset (built once)."""
        cache = self._offsets
        if lane_index not in cache:
            net = self.network
            lane = net.get_lane(lane_index)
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
            cache[lane_index] = offsets
        return cache[lane_index]

    def neighbour_vehicles(self, vehicle, lane_index=None):
        """Leader/follower on a lane *and* the lanes just before/after it (junction crossings).

        highway-env tests every vehicle geometrically against every searched lane; here only
        vehicles whose current or target lane lies on one of the searched roads are tested.
        """
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        offsets = self._search_offsets(lane_index)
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
