"""A privileged scripted expert: reads the simulator state (never the image) and drives the route.

The paper recorded a human with a gamepad; we need demonstrations of at least that quality,
reproducibly. The expert combines:

* **lateral**: pure pursuit on the route centreline (geometric, so it stays stable at the 5 Hz
  policy rate, where highway-env's 15 Hz-tuned proportional steering gains oscillate);
* **longitudinal**: IDM towards a cruise speed limited by the route's curvature ahead; the
  leader is the nearest vehicle *in the planned path* (not only in the same lane), which covers
  vehicles merging in at junctions and roundabouts;
* **yielding**: constant-speed predictions of nearby vehicles (along their lanes) against the ego's predicted
  path; a predicted conflict within the horizon becomes a virtual stopped leader before the
  conflict point (highway-env's ``RegulatedRoad`` never makes a plain-``Vehicle`` ego yield);
* **speed limits**: the cruise speed is the lowest limit of the route within 30 m ahead;
* **lane changes** on multi-lane roads: only to reach the lane its next turn leaves from, with
  MOBIL's safety criterion (the new follower's IDM braking) and a free gap ahead. (Discretionary
  MOBIL changes for speed gain are not made: the towns' turn rules left that branch unable
  to pick any lane; re-enabling it changes the expert's data, so it is a decision of its own.)

It runs *inside* the env (``DrivingEnv(expert=True)`` writes ``"expert_action"`` every step),
because the simulator state lives in each worker of a ``ParallelEnv``/collector while policies
run in the parent. :func:`make_expert` is the policy that reads that entry.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from semi_torchrl.envs.action import controls_to_action
from semi_torchrl.envs.bev import lane_points
from semi_torchrl.envs.blocks import is_road
from semi_torchrl.envs.prediction import (
    BODY_RADIUS,
    body_discs,
    conflict_in_window,
    headings_of,
    in_junction,
    junction_priority,
)

if TYPE_CHECKING:
    from semi_torchrl.envs.driving_env import DrivingEnv

A_MAX, B_COMFORT = 2.5, 4.0  # IDM: max acceleration, comfortable deceleration (m/s²)
TIME_HEADWAY, GAP_MIN, DELTA = 1.5, 4.0, 4.0
A_LAT_MAX = 2.5  # m/s², curve speed limit
HORIZON, DT_PRED = 4.0, 0.2
TIME_GAP = 1.5  # s: a car crossing our path this long before/after us is still a conflict  # conflict prediction horizon and step (s)
CONFLICT_MARGIN = 0.3  # m between the predicted car bodies (see prediction.conflict_in_window)
PATH_HALF_WIDTH = 2.4  # m, a vehicle closer than this to the path is "in the path"
MOBIL_SAFE_BRAKE, LANE_CHANGE_COOLDOWN = 2.0, 2.0

# The expert's privileged state as a vector (``DrivingEnv``'s ``"expert_state"``, recorded in
# datasets): what its pedals are a function of. An auxiliary regression target for a policy's
# features (``SEMINet(aux_dim=...)``) and the inputs of the privileged fit that showed the
# expert's brake labels learnable from its state (benchmarks/results/brake_diagnosis.md).
EXPERT_STATE = ("speed", "leader_gap", "leader_speed", "no_leader", "closing_speed", "yield_gap",
                "no_yield", "curve_speed", "speed_limit")
EXPERT_STATE_DIM = len(EXPERT_STATE)
_SPEED, _GAP, _YGAP = 14.0, 70.0, 45.0  # m/s, m, m: each feature scaled to about [0, 1]


def privileged_features(inputs: tuple) -> np.ndarray:
    """``ExpertDriver.last_inputs`` as the float32 vector :data:`EXPERT_STATE` (scaled to ~[0, 1];
    an absent leader or yield point reads as the far end of its range plus a flag)."""
    if not inputs:
        return np.zeros(EXPERT_STATE_DIM, np.float32)
    v, gap, lead, ygap, v0, limit = inputs
    has_lead = gap is not None
    return np.array([
        v / _SPEED, min(gap, _GAP) / _GAP if has_lead else 1.0, lead / _SPEED, float(not has_lead),
        (v - lead) / _SPEED if has_lead else 0.0,
        min(ygap, _YGAP) / _YGAP if ygap is not None else 1.0, float(ygap is None), v0 / _SPEED, limit / _SPEED,
    ], np.float32)  # fmt: skip


def idm_acceleration(speed: float, v0: float, gap: float | None, lead_speed: float) -> float:
    """Intelligent Driver Model acceleration (free road when ``gap`` is None)."""
    acc = A_MAX * (1.0 - (max(speed, 0.0) / max(v0, 0.1)) ** DELTA)
    if gap is not None:
        dv = speed - lead_speed
        s_star = GAP_MIN + max(0.0, speed * TIME_HEADWAY + speed * dv / (2 * np.sqrt(A_MAX * B_COMFORT)))
        acc -= A_MAX * (s_star / max(gap, 0.5)) ** 2
    return float(acc)


class ExpertDriver:
    """Computes the expert command ``[throttle, brake, steer]`` for the current state of an env."""

    def __init__(self, env: DrivingEnv) -> None:
        self.env = env
        self.cruise = 10.0  # m/s, re-read from the route's speed limits on every command

    def reset(self) -> None:
        # The lane change in progress, as the full lane index: a bare lane number outlived its
        # road and steered the ego, unchecked, into a lane of the next road (3 of the expert's 4
        # crashes in grid on 2500-frame routes; tests/test_towns_env.py).
        self.target_lane: tuple[str, str, int] | None = None
        self.last_change_time = -np.inf
        self.last_reason = "free"
        self.last_inputs: tuple = ()

    # -------------------------------------------------------------- geometry
    def _path(self, length: float = 60.0, step: float = 1.0) -> np.ndarray:
        """World points of the planned path ahead of the ego, every ``step`` m, ``[N, 2]``."""
        env, ego = self.env, self.env.ego
        net = env.sim.road.network
        k = env.route_k
        pts, remaining = [], length
        for j in range(k, len(env.route)):
            a, b, lane_id = env.route[j]
            if j == k and self.target_lane is not None and self.target_lane[:2] == (a, b):
                lane_id = self.target_lane[2]
            lane = net.get_lane((a, b, lane_id))
            s0 = lane.local_coordinates(ego.position)[0] if j == k else 0.0
            s0 = float(np.clip(s0, 0.0, lane.length))
            n = int(max(1, min(remaining, lane.length - s0) // step))
            s = s0 + step * np.arange(1, n + 1)
            seg = lane_points(lane, s, np.zeros_like(s))
            prev = pts[-1][-1] if pts else ego.position
            gap = float(np.linalg.norm(seg[0] - prev))
            if gap > 1.5 * step:  # lanes of a junction need not touch: bridge the gap
                t = np.arange(1, int(gap // step) + 1)[:, None] * step / gap
                seg = np.concatenate([prev + t * (seg[0] - prev), seg], 0)
            pts.append(seg)
            remaining -= n * step
            if remaining <= step:
                break
        if not pts:
            return ego.position[None] + ego.direction[None] * step
        return np.concatenate(pts, 0)

    def _steer(self, path: np.ndarray) -> float:
        ego = self.env.ego
        ld = float(np.clip(0.3 * ego.speed + 2.5, 3.0, 12.0))
        # Target chosen by arc length along the path, so it never jumps across a junction.
        arc = np.cumsum(np.linalg.norm(np.diff(path, axis=0, prepend=ego.position[None]), axis=1))
        idx = int(np.argmax(arc >= ld)) if (arc >= ld).any() else len(path) - 1
        # Pure pursuit cuts a bend of radius R by about ld²/2R (a metre in a tight junction turn,
        # enough to touch the car turning beside us): shift the target outwards by that much.
        j0, j1 = max(idx - 3, 0), min(idx + 3, len(path) - 1)
        target = path[idx]
        if j1 - j0 >= 2:
            d0, d1 = path[j0 + 1] - path[j0], path[j1] - path[j1 - 1]
            turn = (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0]) + np.pi) % (2 * np.pi) - np.pi
            kappa = turn / max(float(arc[j1] - arc[j0]), 1e-3)
            h = np.arctan2(*(path[j1] - path[j0])[::-1])
            target = target - 0.5 * ld**2 * kappa * np.array([-np.sin(h), np.cos(h)])
        dx, dy = target - ego.position
        alpha = np.arctan2(dy, dx) - ego.heading
        alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
        kappa = 2.0 * np.sin(alpha) / max(float(np.hypot(dx, dy)), 1e-3)
        beta = np.arcsin(np.clip(kappa * ego.LENGTH / 2, -1, 1))
        return float(np.arctan(2 * np.tan(beta)))

    def _curve_speed(self, path: np.ndarray, window: int = 6) -> float:
        """Cruise speed capped by the sharpest bend in the next ~40 m (``v² κ ≤ A_LAT_MAX``)."""
        if len(path) < window + 2:
            return self.cruise
        d = np.diff(path, axis=0)
        seg = np.linalg.norm(d, axis=1)
        keep = seg > 1e-3
        d, seg = d[keep], seg[keep]
        if len(d) < window + 1:
            return self.cruise
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        arc = np.cumsum(seg)
        # Curvature over a window of several metres: robust to kinks where lanes join.
        kappa = np.abs(heading[window:] - heading[:-window]) / np.maximum(arc[window:] - arc[:-window], 1.0)
        kmax = float(kappa[:40].max())
        return float(min(self.cruise, np.sqrt(A_LAT_MAX / max(kmax, 1e-4))))

    def _leader_in_path(self, path: np.ndarray, others) -> tuple[float | None, float]:
        """(gap to the nearest vehicle in the path, its speed along the path)."""
        ego = self.env.ego
        best, lead_speed = None, 0.0
        for v in others:
            rel = v.position - ego.position
            if rel @ ego.direction < 0 or np.hypot(*rel) > 70:
                continue
            discs = body_discs(v.position, np.asarray(v.heading))  # a crossing car's body, not its centre
            d = np.linalg.norm(path[:, None] - discs[None], axis=-1).min(1)
            i = int(d.argmin())
            if d[i] < PATH_HALF_WIDTH:
                gap = (i + 1) * 1.0 - ego.LENGTH / 2 - BODY_RADIUS
                if best is None or gap < best:
                    best, lead_speed = gap, float(v.speed * np.cos(v.heading - ego.heading))
        return best, max(lead_speed, 0.0)

    def _yield_gap(self, path: np.ndarray, others) -> float | None:
        """Distance to stop before a predicted crossing conflict, or None.

        Decided on the approach only: inside a junction the expert is committed and clears it
        (stopping there blocks everyone; cars that are physically in the path are IDM leaders).
        """
        ego = self.env.ego
        if in_junction(ego):
            return None
        times = np.arange(DT_PRED, HORIZON + 1e-9, DT_PRED)
        s_ego = np.clip(max(ego.speed, 4.0) * times, 0, len(path) - 1).astype(int)
        ego_pred = path[s_ego]
        ego_h = headings_of(np.concatenate([ego.position[None], path]), ego.heading)[1:][s_ego]
        p_ego = junction_priority(ego)
        gap = None
        for v in others:
            rel = v.position - ego.position
            if np.hypot(*rel) > 45 or rel @ ego.direction < -ego.LENGTH:
                continue  # far away or behind us
            d_path = np.linalg.norm(path[:, None] - body_discs(v.position, np.asarray(v.heading))[None], axis=-1).min()
            if d_path < PATH_HALF_WIDTH:
                continue  # already in our path: the IDM leader handles it
            inside = getattr(v.lane, "junction", False) and np.hypot(*rel) < 15.0
            if (getattr(v, "is_yielding", False) or junction_priority(v) < p_ego) and not inside:
                continue  # it gives way to us (RegulatedRoad); waiting for it would deadlock
            if hasattr(v, "predict_poses"):
                pred, pred_h = v.predict_poses(times)
            else:
                pred = v.position[None] + v.speed * times[:, None] * v.direction[None]
                pred_h = np.full(len(times), v.heading)
            hit = conflict_in_window(ego_pred, ego_h, pred, pred_h, times, TIME_GAP, margin=CONFLICT_MARGIN)
            if hit.any():
                s_conflict = float(s_ego[int(hit.argmax())])
                g = s_conflict - ego.LENGTH
                gap = g if gap is None else min(gap, g)
        return gap

    def _change_lane(self) -> None:
        """Start a change towards the lane the route's next turn leaves from, when it is safe."""
        env, ego = self.env, self.env.ego
        net = env.sim.road.network
        a, b, cur = ego.lane_index
        if self.target_lane is not None and self.target_lane[:2] != (a, b):
            self.target_lane = None  # that road is behind us (a route may come back to it later)
        if (env.sim.time - self.last_change_time < LANE_CHANGE_COOLDOWN or len(net.graph[a][b]) < 2
                or not is_road(ego.lane_index)):
            return
        road = env.sim.road
        if self.target_lane is not None and self.target_lane[2] != cur:
            return  # a change is in progress
        k = env.route_k
        need = cur
        if k + 1 < len(env.route):  # the lane the next junction lane of the route leaves from
            nxt = env.route_lanes[k + 1].position(0.0, 0.0)
            lanes = net.graph[a][b]
            need = int(np.argmin([np.linalg.norm(ln.position(ln.length, 0.0) - nxt) for ln in lanes]))
        if need != cur:  # move towards the lane our next turn leaves from, in time
            step = cur - 1 if need < cur else cur + 1
            front, rear = road.neighbour_vehicles(ego, (a, b, step))
            if rear is None or self._idm_to(rear, ego) >= -MOBIL_SAFE_BRAKE:
                if front is None or ego.lane_distance_to(front) >= ego.LENGTH + 2:
                    self.target_lane, self.last_change_time = (a, b, step), env.sim.time

    def _idm_to(self, follower, leader) -> float:
        v0 = self.cruise if follower is self.env.ego else max(getattr(follower, "target_speed", follower.speed), 1.0)
        if leader is None:
            return idm_acceleration(follower.speed, v0, None, 0.0)
        gap = follower.lane_distance_to(leader) - (follower.LENGTH + leader.LENGTH) / 2
        return idm_acceleration(follower.speed, v0, gap, leader.speed)

    # -------------------------------------------------------------- command
    def act(self) -> np.ndarray:
        """The expert's ``[throttle, brake, steer]`` for the current state."""
        env, ego = self.env, self.env.ego
        others = [v for v in env.sim.road.vehicles if v is not ego]
        self.cruise = env.speed_limit_ahead()
        self._change_lane()
        path = self._path()
        steering = self._steer(path)
        v0 = self._curve_speed(path)
        gap, lead_speed = self._leader_in_path(path, others)
        acc = idm_acceleration(ego.speed, v0, gap, lead_speed)
        terms = [(idm_acceleration(ego.speed, v0, None, 0.0), "free"), (acc if gap is not None else np.inf, "leader")]
        ygap = self._yield_gap(path, others)
        if ygap is not None:
            y = idm_acceleration(ego.speed, v0, ygap, 0.0)
            terms.append((y, "yield"))
            acc = min(acc, y)
        # What bound the command (diagnostics: benchmarks/diagnostics/crash_diagnosis.py): the free road
        # (speed limit, bend), the leader in the path, or a predicted conflict to yield to.
        self.last_reason = min(terms)[1]
        self.last_inputs = (ego.speed, gap, lead_speed, ygap, v0, self.cruise)  # its privileged state
        return controls_to_action(acc, steering, speed=ego.speed)

    def state(self) -> np.ndarray:
        """The privileged state behind the last :meth:`act` (:func:`privileged_features`)."""
        return privileged_features(self.last_inputs)


class _ReadExpertAction(nn.Module):
    def forward(self, expert_action: torch.Tensor) -> torch.Tensor:
        return expert_action.clone()


def make_expert(env=None) -> TensorDictModule:
    """The expert as a TorchRL policy: copies the env's ``"expert_action"`` into ``"action"``.

    ``env`` (optional) is checked to be a ``make_env(..., expert=True)`` env, so a missing
    ``expert_action`` entry fails here with a clear message instead of deep inside a rollout.
    """
    if env is not None and "expert_action" not in env.observation_spec.keys():
        raise ValueError(
            "this env does not compute expert actions; build it with make_env(..., expert=True)"
        )
    return TensorDictModule(_ReadExpertAction(), in_keys=["expert_action"], out_keys=["action"])
