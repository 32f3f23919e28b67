"""The action mapping: ``[throttle, brake, steer]`` ↔ (acceleration, steering angle).

A leaf module (numpy only) so that the env, the expert, teleop and the README share one
definition without importing each other: the pedals command ``throttle·ACCEL_MAX −
brake·BRAKE_MAX`` (m/s²), ``steering angle = steer·STEER_MAX`` (rad, front wheel).

**Driving resistance.** The ego's net acceleration is the pedals' command minus
:func:`resistance` (rolling resistance, drag and engine braking; ~0.9 m/s² at 30 km/h). Why:
highway-env's kinematic model has none, so a throttle held a little above zero integrates to any
speed. Learned policies did exactly that (docs/DESIGN.md, "Towns and environment": every
`central` route of a SEMI policy trained without it ended in a collision, 8 of 10 rear-ending a
slower car at 60–82 km/h, speeds its 50 km/h-capped data never shows, with a mean throttle of
0.07). A real car, and CARLA's, coasts down when the pedal is released, so a small throttle error
settles at a small speed error instead of running away. The expert adds the resistance back
(``controls_to_action(..., speed=)``) and still drives the acceleration it plans.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ACCEL_MAX", "BRAKE_MAX", "STEER_MAX", "ACTION_LOW", "ACTION_HIGH", "ROLLING", "DRAG",
           "action_to_controls", "controls_to_action", "resistance"]

ACCEL_MAX = 4.0  # m/s² at full throttle
BRAKE_MAX = 8.0  # m/s² at full brake
STEER_MAX = np.pi / 4  # rad at |steer| = 1
ACTION_LOW = np.array([0.0, 0.0, -1.0], np.float32)
ACTION_HIGH = np.array([1.0, 1.0, 1.0], np.float32)
ROLLING = 0.25  # m/s², speed-independent part of the resistance (ramped in below 1 m/s)
DRAG = 0.08  # 1/s, speed-proportional part: 0.25 + 0.08 · 8.3 m/s ≈ 0.9 m/s² at 30 km/h


def resistance(speed: float) -> float:
    """Deceleration (m/s², ≥ 0) the road and engine impose at ``speed`` (m/s) with no pedal.

    Zero at standstill and continuous (the rolling part ramps in over the first 1 m/s), so a
    stopped car stays stopped and starting needs no jump in throttle.
    """
    v = max(float(speed), 0.0)
    return ROLLING * min(v, 1.0) + DRAG * v


def action_to_controls(action: np.ndarray) -> tuple[float, float]:
    """``[throttle, brake, steer]`` (already in range) → (acceleration m/s², steering rad)."""
    throttle, brake, steer = (float(x) for x in action)
    return throttle * ACCEL_MAX - brake * BRAKE_MAX, steer * STEER_MAX


def controls_to_action(acceleration: float, steering: float, speed: float = 0.0) -> np.ndarray:
    """The pedals and wheel that give net ``acceleration`` and ``steering`` at ``speed``, clipped.

    Inverse of :func:`action_to_controls` plus the :func:`resistance` at ``speed`` (none at
    the default 0): throttle and brake are never both on.
    """
    command = acceleration + resistance(speed)
    throttle = max(command, 0.0) / ACCEL_MAX
    brake = max(-command, 0.0) / BRAKE_MAX
    a = np.array([throttle, brake, steering / STEER_MAX], np.float32)
    return np.clip(a, ACTION_LOW, ACTION_HIGH)
