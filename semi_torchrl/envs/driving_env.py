"""A gymnasium driving env over highway-env: continuous [throttle, brake, steer], a planned
route, the semantic BEV, and the per-step signals the paper's metrics need.

Why not call highway-env's ``step``/``reset``: with continuous actions several of its
scenarios break (measured on highway-env 1.12.1): merge/roundabout/two-way raise in ``reset``
because their ``_rewards`` assume discrete actions; the ego becomes a plain ``Vehicle`` with no
route (the roundabout/intersection ``plan_route_to`` failure is swallowed silently); braking
drives the ego backwards (``Vehicle.MIN_SPEED = -40``); merge/two-way never truncate; and
intersection spends most of a step deep-copying the ego to predict its trajectory. So this
module keeps highway-env's roads and traffic, and owns the ego, its route, the stepping loop,
termination and observations.

Action mapping (documented in the README): ``acceleration = throttle·ACCEL_MAX −
brake·BRAKE_MAX`` (m/s²), ``steering angle = steer·STEER_MAX`` (rad, front wheel). Actions
outside ``[0,1]×[0,1]×[-1,1]`` are clipped and counted (``num_clipped_actions``, and the
``action_clipped`` flag of the step); NaN/inf actions raise ``ValueError``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers the scenarios)
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import load_env_creator
from highway_env.utils import wrap_to_pi
from highway_env.vehicle.kinematics import Vehicle

from semi_torchrl.envs.action import ACTION_HIGH, ACTION_LOW, action_to_controls
from semi_torchrl.envs.bev import BEVRasteriser, VehicleBox
from semi_torchrl.envs.expert import ExpertDriver
from semi_torchrl.envs.towns import Town, check_seed, get_town

BRAKE_LIGHT_THRESHOLD = 0.05  # previous brake above this lights the confounder
MAX_SPEED = 40.0
OFFROAD_MARGIN = 1.0  # m beyond the nearest lane's edge (the whole car has left the road)


class EgoVehicle(Vehicle):
    """The controlled car: speed clamped to [0, MAX_SPEED] and a cheap trajectory prediction."""

    MIN_SPEED = 0.0
    MAX_SPEED = MAX_SPEED

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = float(np.clip(self.speed, 0.0, self.MAX_SPEED))

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        # Straight-line prediction: highway-env deep-copies the vehicle and integrates it, which
        # dominated intersection steps; only conflict checks of other vehicles use it.
        times = np.asarray(times, float)
        pos = self.position[None] + self.speed * times[:, None] * self.direction[None]
        return list(pos), [self.heading] * len(times)


def _scenario_class(env_id: str) -> type:
    base = load_env_creator(gym.spec(env_id).entry_point)
    # Neutralise the reward/info code that assumes discrete actions; rewards are not used here.
    return type(
        f"Continuous{base.__name__}",
        (base,),
        {"_info": lambda self, obs, action=None: {}, "_reward": lambda self, action: 0.0},
    )


class DrivingEnv(gym.Env):
    """One town of the suite as a gymnasium env with a Dict observation (see DESIGN.md keys)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        town: str,
        *,
        bev_size: int = 64,
        meters_per_pixel: float = 0.75,
        policy_frequency: int = 5,
        simulation_frequency: int = 15,
        max_steps: int | None = None,
        density: float = 1.0,
        confounded: bool = False,
        expert: bool = False,
        offroad_is_collision: bool = True,
        render_mode: str | None = None,
    ) -> None:
        self.town: Town = get_town(town)
        for name, val in (("policy_frequency", policy_frequency), ("simulation_frequency", simulation_frequency)):
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise ValueError(f"{name} must be a positive int (Hz), got {val!r}")
        if simulation_frequency % policy_frequency:
            raise ValueError(
                f"simulation_frequency ({simulation_frequency} Hz) must be a multiple of "
                f"policy_frequency ({policy_frequency} Hz), otherwise each step simulates the "
                "wrong duration; e.g. policy 5 Hz with simulation 15 Hz, or 10 Hz with 20 Hz"
            )
        max_steps = self.town.max_steps if max_steps is None else max_steps
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        if not isinstance(density, int | float) or not 0.0 <= density <= 4.0:
            raise ValueError(f"density must be a number in [0, 4], got {density!r}")
        if not self.town.density_keys and density > 1.0:
            raise ValueError(
                f"town {self.town.name!r} has hard-coded traffic: density can only thin it "
                f"(0 ≤ density ≤ 1), got {density}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.policy_frequency, self.simulation_frequency = policy_frequency, simulation_frequency
        self.max_steps, self.density = max_steps, float(density)
        self.confounded, self.offroad_is_collision = bool(confounded), bool(offroad_is_collision)
        self.metadata = {**self.metadata, "render_fps": policy_frequency}

        config: dict[str, Any] = {
            "action": {"type": "ContinuousAction"},
            "observation": {"type": "Kinematics"},
            "simulation_frequency": simulation_frequency,
            "policy_frequency": policy_frequency,
            "duration": 1e9,  # episodes end here, not in highway-env
            "offscreen_rendering": True,
            **dict(self.town.config),
        }
        for key in self.town.density_keys:
            val = config.get(key, _scenario_class(self.town.env_id).default_config()[key])
            config[key] = type(val)(val * density) if key != "spawn_probability" else min(1.0, val * density)
        self.sim = _scenario_class(self.town.env_id)(config=config)
        lanes = [lane for f in self.sim.road.network.graph.values() for ls in f.values() for lane in ls]
        self.bev = BEVRasteriser(lanes, size=bev_size, meters_per_pixel=meters_per_pixel)
        self.expert = None
        if expert:
            self.expert = ExpertDriver(self)
        self.num_clipped_actions = 0
        self._fresh_seed: int | None = None
        self.ego: EgoVehicle | None = None
        self.route: list[tuple[str, str, int]] = []

        H = W = self.bev.size
        obs = {
            "pixels": spaces.Box(0, 255, (3, H, W), np.uint8),
            "speed": spaces.Box(0.0, MAX_SPEED, (1,), np.float32),
            "collision": spaces.Box(0, 1, (1,), np.bool_),
            "action_clipped": spaces.Box(0, 1, (1,), np.bool_),
            "route_heading_error": spaces.Box(-np.pi, np.pi, (1,), np.float32),
            "route_lateral_offset": spaces.Box(-np.inf, np.inf, (1,), np.float32),
            "route_progress": spaces.Box(0.0, 1.0, (1,), np.float32),
        }
        if self.expert is not None:
            obs["expert_action"] = spaces.Box(ACTION_LOW, ACTION_HIGH, (3,), np.float32)
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(ACTION_LOW, ACTION_HIGH, (3,), np.float32)

    # ------------------------------------------------------------------ route
    def _plan_route(self) -> list[tuple[str, str, int]]:
        net = self.sim.road.network
        start_lane = self.ego.lane_index
        dest = self.town.destinations[int(self.np_random.integers(len(self.town.destinations)))]
        if self.town.laps > 1 or dest == self.town.start:  # closed circuit
            loop = [start_lane[:2]]
            while True:
                nxt = next(iter(net.graph[loop[-1][1]]))
                if (loop[-1][1], nxt) == loop[0]:
                    break
                loop.append((loop[-1][1], nxt))
            roads = loop * self.town.laps
        elif start_lane[1] == dest:
            roads = [start_lane[:2]]
        else:
            path = net.shortest_path(start_lane[1], dest)
            if not path:
                raise RuntimeError(f"no path from {start_lane} to {dest!r} in {self.town.name}")
            roads = [start_lane[:2]] + list(zip(path[:-1], path[1:], strict=True))
        return self._assign_lanes(roads, start_lane[2])

    def _assign_lanes(self, roads, first_lane: int) -> list[tuple[str, str, int]]:
        """Pick, for each road of the route, the lane continuing the previous one."""
        net = self.sim.road.network
        route = [(roads[0][0], roads[0][1], first_lane)]
        for a, b in roads[1:]:
            prev = net.get_lane(route[-1])
            end = prev.position(prev.length, 0)
            n = len(net.graph[a][b])
            best = min(range(n), key=lambda i: np.linalg.norm(net.get_lane((a, b, i)).position(0, 0) - end))
            route.append((a, b, best))
        return route

    def _set_route(self, route: list[tuple[str, str, int]]) -> None:
        net = self.sim.road.network
        self.route = route
        self.route_lanes = [net.get_lane(i) for i in route]
        lengths = np.array([lane.length for lane in self.route_lanes])
        self.route_start_s = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        self.route_length = float(lengths.sum())
        self.bev.set_route(self.route_lanes)

    def _update_route(self) -> None:
        """Advance along the route; follow the ego onto another lane of the same road."""
        ego_lane = self.ego.lane_index
        for k in range(self.route_k, min(self.route_k + 3, len(self.route))):
            if self.route[k][:2] == ego_lane[:2]:
                if k > self.route_k:
                    self.route_k = k
                if self.route[k][2] != ego_lane[2]:
                    roads = [r[:2] for r in self.route[k:]]
                    new = self.route[:k] + self._assign_lanes(roads, ego_lane[2])
                    self._set_route(new)
                break
        # Junction lanes need not touch: hand over to the next route lane as soon as it is the
        # closer one (lane distance counts both lateral offset and overshoot of the lane ends).
        pos = self.ego.position
        while (
            self.route_k + 1 < len(self.route)
            and self.route_lanes[self.route_k + 1].distance(pos) < self.route_lanes[self.route_k].distance(pos)
        ):
            self.route_k += 1

    def route_signals(self) -> tuple[float, float, float]:
        """(heading error rad, lateral offset m, progress) w.r.t. the current route lane."""
        lane = self.route_lanes[self.route_k]
        s, lat = lane.local_coordinates(self.ego.position)
        err = float(wrap_to_pi(self.ego.heading - lane.heading_at(float(np.clip(s, 0, lane.length)))))
        prog = (self.route_start_s[self.route_k] + float(np.clip(s, 0, lane.length))) / self.route_length
        return err, float(lat), float(np.clip(prog, 0.0, 1.0))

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
        sim = self.sim
        gym.Env.reset(sim, seed=int(self.np_random.integers(2**31)))
        sim.time = sim.steps = 0
        sim.done = False
        sim._reset()
        old = sim.vehicle
        ego = EgoVehicle(sim.road, old.position.copy(), old.heading, old.speed)
        sim.road.vehicles[sim.road.vehicles.index(old)] = ego
        sim.controlled_vehicles = [ego]
        self.ego = ego
        if self.density < 1.0 and not self.town.density_keys:
            others = [v for v in sim.road.vehicles if v is not ego]
            keep = self.np_random.random(len(others)) < self.density
            sim.road.vehicles = [ego] + [v for v, k in zip(others, keep, strict=True) if k]
        self.route_k = 0
        self._set_route(self._plan_route())
        self.steps = 0
        self.prev_brake = 0.0
        self.last_action = np.zeros(3, np.float32)
        if self.expert is not None:
            self.expert.reset()
        return self._observe(collision=False, clipped=False), {"route": list(self.route)}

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
        frames = self.simulation_frequency // self.policy_frequency
        for _ in range(frames):
            sim.road.act()
            sim.road.step(1.0 / self.simulation_frequency)
            sim.steps += 1
        sim.time += 1.0 / self.policy_frequency
        if hasattr(sim, "_spawn_vehicle"):  # intersection keeps traffic flowing
            sim._clear_vehicles()
            sim._spawn_vehicle(spawn_probability=sim.config["spawn_probability"])
        self.steps += 1
        self._fresh_seed = None
        self.prev_brake = float(clipped_a[1])
        self.last_action = clipped_a
        self._update_route()
        offroad = self.offroad_is_collision and not self.ego.lane.on_lane(
            self.ego.position, margin=OFFROAD_MARGIN
        )
        collision = bool(self.ego.crashed or offroad)
        obs = self._observe(collision=collision, clipped=clipped)
        progress = float(obs["route_progress"][0])
        completed = progress >= 1.0 - 1e-6 or (
            self.route_k == len(self.route) - 1
            and self.route_lanes[-1].local_coordinates(self.ego.position)[0] >= self.route_lanes[-1].length - 1.0
        )
        terminated = collision
        truncated = (self.steps >= self.max_steps or completed) and not terminated
        info = {"crashed": bool(self.ego.crashed), "offroad": bool(offroad), "route_completed": bool(completed)}
        return obs, 0.0, terminated, truncated, info

    def vehicle_boxes(self) -> tuple[VehicleBox, list[VehicleBox]]:
        def box(v):
            return VehicleBox(float(v.position[0]), float(v.position[1]), float(v.heading), v.LENGTH, v.WIDTH)

        return box(self.ego), [box(v) for v in self.sim.road.vehicles if v is not self.ego]

    def _observe(self, *, collision: bool, clipped: bool) -> dict[str, np.ndarray]:
        ego_box, others = self.vehicle_boxes()
        brake_light = self.confounded and self.prev_brake > BRAKE_LIGHT_THRESHOLD
        err, lat, prog = self.route_signals()
        obs = {
            "pixels": self.bev.render(ego_box, others, brake_light=brake_light),
            "speed": np.array([self.ego.speed], np.float32),
            "collision": np.array([collision]),
            "action_clipped": np.array([clipped]),
            "route_heading_error": np.array([err], np.float32),
            "route_lateral_offset": np.array([lat], np.float32),
            "route_progress": np.array([prog], np.float32),
        }
        if self.expert is not None:
            obs["expert_action"] = self.expert.act().astype(np.float32)
        return obs

    def render(self) -> np.ndarray | None:
        """The current BEV as an ``[H, W, 3]`` RGB frame (what a video recorder wants)."""
        ego_box, others = self.vehicle_boxes()
        brake_light = self.confounded and self.prev_brake > BRAKE_LIGHT_THRESHOLD
        return self.bev.render(ego_box, others, brake_light).transpose(1, 2, 0).copy()
