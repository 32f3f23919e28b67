"""A gymnasium driving env on the town maps: continuous [throttle, brake, steer], a route of
random destinations, the semantic BEV, and the per-step signals the metrics need.

The world is highway-env's own parts (``RoadNetwork`` of blocks, ``RegulatedRoad``, IDM/MOBIL
traffic and its collision checks, see ``envs/town_map.py`` and ``envs/traffic.py``); this module
owns the ego, its route, the stepping loop, termination and observations. highway-env's
``AbstractEnv`` is not used: its ``step``/``reward``/``info`` assume discrete actions and its
scenarios build their own roads.

A test (paper §5.1) runs until the frame cap (``max_steps``, 2500 by default) or a termination:
a collision (with a vehicle, or leaving the road when ``offroad_is_collision``) or *agent
blocked* (no progress along the route for ``blocked_after_s`` seconds while nothing is ahead,
which ends a test in the CARLA Leaderboard). Routes never run out: the route is a chain of
random destinations, extended as the ego advances.

Action mapping: ``envs/action.py``. Actions outside ``[0,1]×[0,1]×[-1,1]`` are clipped and
counted (``num_clipped_actions``, the step's ``action_clipped``); NaN/inf raise ``ValueError``.
With ``expert=True`` each observation carries the expert's ``expert_action`` and ``expert_state``.
"""

from __future__ import annotations

from functools import cache, lru_cache
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from highway_env.vehicle.kinematics import Vehicle

from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW, action_to_controls, resistance
from semi_torchrl.envs.bev import (
    BEVRasteriser,
    VehicleBox,
    WorldGrid,
    check_bev_options,
    rasterise_map,
    static_resolution,
)
from semi_torchrl.envs.expert import EXPERT_STATE_DIM, ExpertDriver
from semi_torchrl.envs.prediction import _Predict
from semi_torchrl.envs.route import RoutePlanner
from semi_torchrl.envs.town_map import get_map
from semi_torchrl.envs.towns import Town, check_seed, get_town
from semi_torchrl.envs.traffic import LaneLocator, TownRoad, TrafficManager, _LocalLane

DEFAULT_POLICY_FREQUENCY = 5  # Hz: the control rate of every preset but the 10 Hz ones
BRAKE_LIGHT_THRESHOLD = 0.05  # previous commanded brake above this lights the confounder
# The light shows the brake commanded a frame ago: "action", the action stepped with (a policy's
# at evaluation); "expert", the expert's label, when it drives under DART noise (an actuator
# perturbation must not light it: docs/protocol.md, "The confounded suite")
LIGHT_SOURCES = ("action", "expert")
MAX_SPEED = 40.0
OFFROAD_MARGIN = 1.0  # m beyond the nearest lane's edge (the whole car has left the road)
BLOCKED_SPEED, BLOCKED_CLEAR = 0.5, 15.0  # m/s "not moving"; m of free path that makes it "blocked"
TRAFFIC_RADIUS = 40.0  # m, the surrounding traffic of the min-speed infraction


@cache
def _locator(map_name: str) -> LaneLocator:
    return LaneLocator(get_map(map_name))


@lru_cache(maxsize=8)
def _static_grid(map_name: str, resolution: float) -> WorldGrid:
    return rasterise_map(get_map(map_name).lanes, resolution)


class EgoVehicle(_Predict, _LocalLane, Vehicle):
    """The controlled car: driving resistance (``envs.action.resistance``), speed clamped to
    [0, MAX_SPEED], local lane search, a prediction along its route (``planned``, set by the env)
    for the traffic's conflict checks."""

    MIN_SPEED = 0.0
    MAX_SPEED = MAX_SPEED

    def __init__(self, road, position, heading, speed, locator: LaneLocator) -> None:
        self.locator = locator
        super().__init__(road, position, heading, speed)

    def step(self, dt: float) -> None:
        command = self.action.get("acceleration", 0.0)
        if not self.crashed:  # a crashed car's action is overridden by highway-env anyway
            self.action["acceleration"] = float(command) - resistance(self.speed)
        super().step(dt)
        self.action["acceleration"] = command  # the pedals' command stays what was asked
        self.speed = float(np.clip(self.speed, 0.0, self.MAX_SPEED))


class _Sim:
    """The simulator state the expert and the env share: the road and the clock."""

    def __init__(self, road: TownRoad) -> None:
        self.road, self.time, self.steps = road, 0.0, 0


class DrivingEnv(RoutePlanner, gym.Env):
    """One town of the suite as a gymnasium env with a Dict observation (see DESIGN.md keys)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        town: str,
        *,
        bev_size: int = 64,
        meters_per_pixel: float = 0.85,
        ego_row_fraction: float = 0.78,
        policy_frequency: int = DEFAULT_POLICY_FREQUENCY,
        simulation_frequency: int = 15,
        max_steps: int | None = None,
        density: float = 1.0,
        confounded: bool = False,
        light_source: str = "action",
        expert: bool = False,
        offroad_is_collision: bool = True,
        blocked_after_s: float = 30.0,
        start_braked: bool = False,
        render_mode: str | None = None,
    ) -> None:
        self.town: Town = get_town(town)
        for name, val in (("policy_frequency", policy_frequency), ("simulation_frequency", simulation_frequency)):
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ValueError(f"{name} must be a positive int (Hz), got {val!r}")
        if simulation_frequency % policy_frequency:
            raise ValueError(f"simulation_frequency ({simulation_frequency} Hz) must be a multiple of "
                             f"policy_frequency ({policy_frequency} Hz), otherwise each step simulates the "
                             "wrong duration; e.g. policy 5 Hz with simulation 15 Hz, or 10 Hz with 20 Hz")
        max_steps = self.town.max_steps if max_steps is None else max_steps
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        if not isinstance(density, int | float) or not 0.0 <= density <= 4.0:
            raise ValueError(f"density must be a number in [0, 4], got {density!r}")
        if not isinstance(blocked_after_s, int | float) or blocked_after_s <= 0:
            raise ValueError(f"blocked_after_s must be a positive number of seconds, got {blocked_after_s!r}")
        if not isinstance(start_braked, bool):
            raise ValueError(f"start_braked must be true or false, got {start_braked!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if light_source not in LIGHT_SOURCES:
            raise ValueError(f"light_source must be one of {', '.join(LIGHT_SOURCES)}, got {light_source!r}")
        if light_source == "expert" and not expert:
            raise ValueError("light_source='expert' lights the lamp from the expert's label: it needs expert=True")
        self.light_source = light_source
        # A car that waits at its start with the brake held, as after parking: its previous
        # command is a full brake, so the confounded suite's light is lit on the first frame and a
        # copycat of its own brake never pulls away (docs/protocol.md, "The confounded suite").
        self.start_braked = start_braked
        self.render_mode = render_mode
        self.policy_frequency, self.simulation_frequency = policy_frequency, simulation_frequency
        self.max_steps, self.density = max_steps, float(density)
        self.confounded, self.offroad_is_collision = bool(confounded), bool(offroad_is_collision)
        self.blocked_after_s = float(blocked_after_s)
        self.metadata = {**self.metadata, "render_fps": policy_frequency}
        check_bev_options(bev_size, meters_per_pixel, ego_row_fraction)
        self.tmap = get_map(self.town.map_name)
        self.locator = _locator(self.town.map_name)
        static = _static_grid(self.town.map_name, static_resolution(meters_per_pixel))
        self.bev = BEVRasteriser(
            self.tmap.lanes, size=bev_size, meters_per_pixel=meters_per_pixel,
            ego_row_fraction=ego_row_fraction, static=static,
        )
        self.traffic_count = int(round(self.town.traffic * self.density))
        self.sim: _Sim | None = None
        self.expert = ExpertDriver(self) if expert else None
        self.num_clipped_actions = 0
        self._fresh_seed: int | None = None
        self.ego: EgoVehicle | None = None
        self.route: list[tuple[str, str, int]] = []

        H = W = self.bev.size
        f1 = {"shape": (1,), "dtype": np.float32}
        obs = {
            "pixels": spaces.Box(0, 255, (3, H, W), np.uint8),
            "speed": spaces.Box(0.0, MAX_SPEED, **f1),
            "collision": spaces.Box(0, 1, (1,), np.bool_),
            "crashed": spaces.Box(0, 1, (1,), np.bool_),
            "offroad": spaces.Box(0, 1, (1,), np.bool_),
            "blocked": spaces.Box(0, 1, (1,), np.bool_),
            "action_clipped": spaces.Box(0, 1, (1,), np.bool_),
            "route_heading_error": spaces.Box(-np.pi, np.pi, **f1),
            "route_lateral_offset": spaces.Box(-np.inf, np.inf, **f1),
            "route_distance": spaces.Box(0.0, np.inf, **f1),
            "speed_limit": spaces.Box(0.0, MAX_SPEED, **f1),
            "traffic_speed": spaces.Box(0.0, MAX_SPEED, **f1),
        }
        if self.expert is not None:
            obs["expert_action"] = spaces.Box(ACTION_LOW, ACTION_HIGH, (3,), np.float32)
            obs["expert_state"] = spaces.Box(-np.inf, np.inf, (EXPERT_STATE_DIM,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (3,), np.float32)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            seed = check_seed(seed)
        elif self._fresh_seed is not None:
            # Resetting a seeded episode that has not started yet replays it: TorchRL's
            # ``set_seed`` resets once and ``rollout`` resets again; both must give route ``seed``.
            seed = self._fresh_seed
        self._fresh_seed = seed
        super().reset(seed=seed)
        rng = self.np_random
        road = TownRoad(self.tmap.network, np.random.default_rng(int(rng.integers(2**31))), self.locator)
        self.sim = _Sim(road)
        k = int(rng.integers(len(self.tmap.spawn_index)))
        a, b, i, s = self.tmap.spawn_index[k]
        lane = self.tmap.network.graph[a][b][i]
        ego = EgoVehicle(road, lane.position(s, 0.0), lane.heading_at(s), 0.0, self.locator)
        ego.lane_index, ego.lane = (a, b, i), lane
        road.vehicles.append(ego)
        self.ego = ego
        self.traffic = TrafficManager(self.tmap, road, self.traffic_count)
        self.traffic.populate(ego, rng)
        self.route, self.route_lanes, self.route_start_s, self.route_length = [], [], [], 0.0
        self.route_k, self._view_k, self._dist0 = 0, -1, float(s)
        self._append_lanes([(a, b, i)])
        self._extend_route()
        self._draw_route()
        ego.planned = self.route_lanes[:3]
        self.steps = 0
        self.prev_brake = self._expert_brake = 1.0 if self.start_braked else 0.0
        self.last_action = np.zeros(3, np.float32)
        self._still_since, self._still_at = 0.0, 0.0
        if self.expert is not None:
            self.expert.reset()
        obs = self._observe(crashed=False, offroad=False, blocked=False, clipped=False)
        return obs, {"route": list(self.route)}

    def _path_free(self) -> bool:
        """Nothing within ``BLOCKED_CLEAR`` m ahead in the ego's lane (oncoming cars 3 m aside don't count)."""
        ego, side = self.ego, np.array([-self.ego.direction[1], self.ego.direction[0]])
        rel = [v.position - ego.position for v in self.sim.road.vehicles if v is not ego]
        return not any(0.0 < r @ ego.direction < BLOCKED_CLEAR + ego.LENGTH and abs(r @ side) < 2.0 for r in rel)

    def step(self, action):
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (3,):
            raise ValueError(f"action must have 3 entries [throttle, brake, steer], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        clipped_a = np.clip(a, ACTION_LOW, ACTION_HIGH)
        clipped = bool((clipped_a != a).any())
        self.num_clipped_actions += clipped
        accel, steering = action_to_controls(clipped_a)
        self.ego.action = {"acceleration": accel, "steering": steering}
        sim = self.sim
        for _ in range(self.simulation_frequency // self.policy_frequency):
            sim.road.act()
            sim.road.step(1.0 / self.simulation_frequency)
            sim.steps += 1
        sim.time += 1.0 / self.policy_frequency
        self.traffic.maintain(self.ego, self.np_random, 1.0 / self.policy_frequency)
        self.steps += 1
        self._fresh_seed = None
        # the brake commanded at the frame just left: the light of the next observation
        self.prev_brake = self._expert_brake if self.light_source == "expert" else float(clipped_a[1])
        self.last_action = clipped_a
        self._update_route()
        offroad = self.offroad_is_collision and not self.ego.lane.on_lane(self.ego.position, margin=OFFROAD_MARGIN)
        crashed = bool(self.ego.crashed)
        dist = self._distance_along()
        if dist - self._still_at > 1.0 or not self._path_free():
            self._still_since, self._still_at = sim.time, dist
        blocked = sim.time - self._still_since >= self.blocked_after_s
        obs = self._observe(crashed=crashed, offroad=offroad, blocked=blocked, clipped=clipped)
        terminated = bool(crashed or offroad or blocked)
        truncated = self.steps >= self.max_steps and not terminated
        info = {"crashed": crashed, "offroad": bool(offroad), "blocked": bool(blocked),
                "traffic_crashes": self.traffic.traffic_crashes, "traffic_stuck": self.traffic.traffic_stuck}
        return obs, 0.0, terminated, truncated, info

    def vehicle_boxes(self) -> tuple[VehicleBox, list[VehicleBox]]:
        def box(v):
            return VehicleBox(float(v.position[0]), float(v.position[1]), float(v.heading), v.LENGTH, v.WIDTH)

        return box(self.ego), [box(v) for v in self.sim.road.vehicles if v is not self.ego]

    def _traffic_speed(self) -> float:
        ego = self.ego
        sp = [v.speed for v in self.sim.road.vehicles
              if v is not ego and np.linalg.norm(v.position - ego.position) < TRAFFIC_RADIUS]
        return float(np.mean(sp)) if sp else float(self.route_lanes[self.route_k].speed_limit)

    def _observe(self, *, crashed: bool, offroad: bool, blocked: bool, clipped: bool) -> dict[str, Any]:
        ego_box, others = self.vehicle_boxes()
        brake_light = self.confounded and self.prev_brake > BRAKE_LIGHT_THRESHOLD
        err, lat, dist = self.route_signals()
        obs = {
            "pixels": self.bev.render(ego_box, others, brake_light=brake_light),
            "speed": np.array([self.ego.speed], np.float32),
            "collision": np.array([bool(crashed or offroad)]),
            "crashed": np.array([bool(crashed)]),
            "offroad": np.array([bool(offroad)]),
            "blocked": np.array([bool(blocked)]),
            "action_clipped": np.array([clipped]),
            "route_heading_error": np.array([err], np.float32),
            "route_lateral_offset": np.array([lat], np.float32),
            "route_distance": np.array([dist], np.float32),
            "speed_limit": np.array([self.route_lanes[self.route_k].speed_limit], np.float32),
            "traffic_speed": np.array([min(self._traffic_speed(), MAX_SPEED)], np.float32),
        }
        if self.expert is not None:
            obs["expert_action"] = self.expert.act().astype(np.float32)
            self._expert_brake = float(np.clip(obs["expert_action"][1], 0.0, 1.0))
            obs["expert_state"] = self.expert.state()
        return obs

    def render(self) -> np.ndarray | None:
        """The current BEV as an ``[H, W, 3]`` RGB frame (what a video recorder wants)."""
        ego_box, others = self.vehicle_boxes()
        brake_light = self.confounded and self.prev_brake > BRAKE_LIGHT_THRESHOLD
        return self.bev.render(ego_box, others, brake_light).transpose(1, 2, 0).copy()
