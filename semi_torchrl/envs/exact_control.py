"""highway-env's IDM and lane-keeping methods with a scalar ``_clip`` in place of ``np.clip``:
the same states to the bit, fewer microseconds.

Why (cProfile of batched evaluation in ``central``; benchmarks/results/bench_sim.md): highway-env
calls ``np.clip`` on Python scalars ~315 times per town step
(``ControlledVehicle.steering_control`` 4×, ``IDMVehicle.act`` 2× and ``IDMVehicle.acceleration``
once per car and per MOBIL query). Each call is ~4 µs of ufunc dispatch on the 2-core host
measured, against 0.2 µs for ``_clip``.

Why the same floats: a clip does no arithmetic; it returns its input or a bound. numpy's clip
loop keeps ``x`` when it equals a bound (so ``-0.0`` clipped at ``0.0`` stays ``-0.0``) and
passes NaN through, and ``min(max(x, lo), hi)`` does both the same way (``max`` / ``min``
return their first argument unless another is strictly larger / smaller). ``_clip`` returns
``np.float64`` as ``np.clip`` does on scalars, so later arithmetic keeps numpy's scalar
semantics (inf on a division by zero, not an exception). Everything else in the methods is
highway-env's code, unchanged (highway-env 1.12.1, MIT licence), so the transcendental functions
stay numpy's. ``tests/test_traffic_exact.py`` pins the hash of every observation, recorded when
this code and the code it replaced gave the same one.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

__all__ = ["ExactClipIDM"]


def _clip(x, lo, hi) -> np.float64:
    return np.float64(min(max(x, lo), hi))


class ExactClipIDM:
    """Mixin before ``IDMVehicle``: its ``act``, ``acceleration`` and ``ControlledVehicle``'s
    ``steering_control``, verbatim but for ``_clip`` (module docstring)."""

    def act(self, action: dict | str = None):
        if self.crashed:
            return
        action = {}
        # Lateral: MOBIL
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = self.steering_control(self.target_lane_index)
        action["steering"] = _clip(action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        # Longitudinal: IDM
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                   rear_vehicle=rear_vehicle)
        # When changing lane, check both current and target lanes
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                        rear_vehicle=rear_vehicle)
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = _clip(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        # Skip ControlledVehicle.act(), or the command will be overridden.
        Vehicle.act(self, action)

    def acceleration(self, ego_vehicle: ControlledVehicle, front_vehicle: Vehicle = None,
                     rear_vehicle: Vehicle = None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2)
        return acceleration

    def steering_control(self, target_lane_index) -> float:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        # Lateral position control
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        # Lateral speed to heading
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        # Heading control
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        # Heading rate to steering angle
        slip_angle = np.arcsin(
            _clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = _clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)
