"""The ego's route: a chain of random destinations, extended as the ego advances, and the lane
it follows on each road.

Why apart from ``envs/driving_env.py``: the route is planning on the town's road graph
(highway-env's ``RoadNetwork``), independent of stepping, observing and terminating. It is a
mixin of :class:`~semi_torchrl.envs.driving_env.DrivingEnv`, reading its ``tmap`` (the town
map), ``ego``, ``bev`` and ``np_random``. Part of what a frame records
(``data.storage.code_fingerprint``).
"""

from __future__ import annotations

import numpy as np
from highway_env.utils import wrap_to_pi

__all__ = ["ROUTE_LOOKAHEAD", "ROUTE_VIEW", "RoutePlanner"]

ROUTE_LOOKAHEAD = 250.0  # m of planned route kept ahead of the ego
ROUTE_VIEW = (20.0, 90.0)  # m of route drawn behind/ahead of the ego in the BEV


class RoutePlanner:
    """Route state (``route``, ``route_lanes``, ``route_start_s``, ``route_length``,
    ``route_k``) and its upkeep; the env's ``reset`` initialises it."""

    def _continue_lanes(self, prev: tuple[str, str, int] | None, roads, first_lane: int = 0):
        """Pick, for each road of ``roads``, the lane continuing the previous one."""
        g = self.tmap.network.graph
        out = []
        for a, b in roads:
            if prev is None:
                out.append((a, b, first_lane))
            else:
                lane = g[prev[0]][prev[1]][prev[2]]
                end = lane.position(lane.length, 0)
                n = len(g[a][b])
                best = min(range(n), key=lambda i: float(np.linalg.norm(g[a][b][i].position(0, 0) - end)))
                out.append((a, b, best))
            prev = out[-1]
        return out

    def _extend_route(self) -> None:
        """Append random destinations until ``ROUTE_LOOKAHEAD`` m of route lie ahead."""
        rng = self.np_random
        edges = self.tmap.road_edges
        while self.route_length - self._dist0 - self._distance_along() < ROUTE_LOOKAHEAD:
            last = self.route[-1]
            while True:
                goal = edges[int(rng.integers(len(edges)))]
                if goal != last[:2]:
                    break
            path = self.tmap.shortest_path(last[1], goal[0])
            roads = list(zip(path[:-1], path[1:], strict=True)) + [goal]
            new = self._continue_lanes(last, roads)
            self._append_lanes(new)

    def _append_lanes(self, new) -> None:
        g = self.tmap.network.graph
        for idx in new:
            lane = g[idx[0]][idx[1]][idx[2]]
            self.route.append(idx)
            self.route_lanes.append(lane)
            self.route_start_s.append(self.route_length)
            self.route_length += float(lane.length)

    def _replan_from(self, k: int, lane_id: int) -> None:
        """The ego moved to lane ``lane_id`` of route road ``k``: re-pick the lanes from there."""
        roads = [r[:2] for r in self.route[k:]]
        del self.route[k:], self.route_lanes[k:], self.route_start_s[k:]
        self.route_length = self.route_start_s[-1] + self.route_lanes[-1].length if self.route else 0.0
        self._append_lanes(self._continue_lanes(None, roads[:1], lane_id) + self._continue_lanes(
            (roads[0][0], roads[0][1], lane_id), roads[1:]))
        self._view_k = -1

    def _draw_route(self) -> None:
        """Rasterise the stretch of route around the ego (re-drawn when the ego reaches a new lane)."""
        if self._view_k == self.route_k:
            return
        self._view_k = self.route_k
        here = self.route_start_s[self.route_k]
        lo, hi = here - ROUTE_VIEW[0], here + ROUTE_VIEW[1] + self.route_lanes[self.route_k].length
        lanes = [ln for ln, s0 in zip(self.route_lanes, self.route_start_s, strict=True)
                 if s0 + ln.length >= lo and s0 <= hi]
        self.bev.set_route(lanes)

    def _update_route(self) -> None:
        """Advance along the route; follow the ego onto another lane of the same road."""
        ego_lane = self.ego.lane_index
        for k in range(self.route_k, min(self.route_k + 3, len(self.route))):
            if self.route[k][:2] == ego_lane[:2]:
                self.route_k = k
                if self.route[k][2] != ego_lane[2]:
                    self._replan_from(k, ego_lane[2])
                break
        # Junction lanes need not touch: hand over to the next route lane as soon as it is the
        # closer one (lane distance counts both lateral offset and overshoot of the lane ends).
        pos = self.ego.position
        while (
            self.route_k + 1 < len(self.route)
            and self.route_lanes[self.route_k + 1].distance(pos) < self.route_lanes[self.route_k].distance(pos)
        ):
            self.route_k += 1
        self._extend_route()
        self._draw_route()
        self.ego.planned = self.route_lanes[self.route_k:self.route_k + 3]

    def _distance_along(self) -> float:
        lane = self.route_lanes[self.route_k]
        s = float(np.clip(lane.local_coordinates(self.ego.position)[0], 0.0, lane.length))
        return self.route_start_s[self.route_k] + s - self._dist0

    def route_signals(self) -> tuple[float, float, float]:
        """(heading error rad, lateral offset m, distance along the route m) w.r.t. the current route lane."""
        lane = self.route_lanes[self.route_k]
        s, lat = lane.local_coordinates(self.ego.position)
        err = float(wrap_to_pi(self.ego.heading - lane.heading_at(float(np.clip(s, 0, lane.length)))))
        return err, float(lat), self._distance_along()

    def speed_limit_ahead(self, horizon: float = 30.0) -> float:
        """The lowest speed limit of the route within ``horizon`` m ahead (what a driver obeys)."""
        here = self._distance_along() + self._dist0
        lim = self.route_lanes[self.route_k].speed_limit
        for k in range(self.route_k + 1, len(self.route)):
            if self.route_start_s[k] > here + horizon:
                break
            lim = min(lim, self.route_lanes[k].speed_limit)
        return float(lim)
