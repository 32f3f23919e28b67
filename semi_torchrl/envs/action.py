"""The action mapping: ``[throttle, brake, steer]`` ↔ (acceleration, steering angle).

A leaf module (numpy only) so that the env, the expert, teleop and the README share one
definition without importing each other: ``acceleration = throttle·ACCEL_MAX −
brake·BRAKE_MAX`` (m/s²), ``steering angle = steer·STEER_MAX`` (rad, front wheel).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ACCEL_MAX", "BRAKE_MAX", "STEER_MAX", "ACTION_LOW", "ACTION_HIGH",
           "action_to_controls", "controls_to_action"]

ACCEL_MAX = 4.0  # m/s² at full throttle
BRAKE_MAX = 8.0  # m/s² at full brake
STEER_MAX = np.pi / 4  # rad at |steer| = 1
ACTION_LOW = np.array([0.0, 0.0, -1.0], np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], np.float32)


def action_to_controls(action: np.ndarray) -> tuple[float, float]:
    """``[throttle, brake, steer]`` (already in range) → (acceleration m/s², steering rad)."""
    throttle, brake, steer = (float(x) for x in action)
    return throttle * ACCEL_MAX - brake * BRAKE_MAX, steer * STEER_MAX


def controls_to_action(acceleration: float, steering: float) -> np.ndarray:
    """Inverse of :func:`action_to_controls` (throttle and brake never both on), clipped."""
    throttle = max(acceleration, 0.0) / ACCEL_MAX
    brake = max(-acceleration, 0.0) / BRAKE_MAX
    a = np.array([throttle, brake, steering / STEER_MAX], np.float32)
    return np.clip(a, ACTION_LOW, ACTION_HIGH)
