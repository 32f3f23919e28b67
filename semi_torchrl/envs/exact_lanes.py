"""highway-env's lanes with cheaper ``local_coordinates``: the same floats, fewer microseconds.

Why (cProfile of batched evaluation in ``central``; benchmarks/results/bench_sim.md): a town step
converts world positions to lane coordinates ~570 times (the traffic's lane search, the route's
progress, the predictions), and each call pays numpy's Python-level dispatch: ``np.dot`` through
the array-function protocol twice for a straight lane, ``np.linalg.norm`` (argument checks, a
``ravel``) for an arc.

Why the same floats: every arithmetic operation is the one highway-env 1.12.1 (MIT licence)
runs, on the same operands, in the same order.

* ``np.dot(a, b)`` and ``a.dot(b)`` are one C function (``PyArray_MatrixProduct2``) on the
  same arrays.
* ``np.linalg.norm(x)`` of a real 1-D array is ``sqrt(x.ravel(order="K").dot(x))`` with numpy's
  ``sqrt`` (numpy 2.x, ``linalg/_linalg.py``). A 1-D float64 ``delta`` is its own ravel.

Everything else is highway-env's code, unchanged. ``tests/test_traffic_exact.py`` checks the
lanes against highway-env's own classes and pins the hash of every observation.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.lane import CircularLane, SineLane, StraightLane

__all__ = ["ExactCircularLane", "ExactSineLane", "ExactStraightLane"]


def _straight_coordinates(lane: StraightLane, position: np.ndarray) -> tuple[float, float]:
    """``StraightLane.local_coordinates`` with ``ndarray.dot`` for ``np.dot``."""
    delta = position - lane.start
    return float(delta.dot(lane.direction)), float(delta.dot(lane.direction_lateral))


class ExactStraightLane(StraightLane):
    """``StraightLane`` with ``ndarray.dot`` for ``np.dot`` (module docstring)."""

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        return _straight_coordinates(self, position)


class ExactSineLane(SineLane):
    """``SineLane`` over the straight lane's cheaper coordinates (module docstring)."""

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        longitudinal, lateral = _straight_coordinates(self, position)
        return longitudinal, lateral - self.amplitude * np.sin(self.pulsation * longitudinal + self.phase)


class ExactCircularLane(CircularLane):
    """``CircularLane`` with ``np.sqrt(delta.dot(delta))`` for ``np.linalg.norm`` (module docstring)."""

    def local_coordinates(self, position: np.ndarray) -> tuple[float, float]:
        delta = position - self.center
        phi = np.arctan2(delta[1], delta[0])
        phi = self.start_phase + utils.wrap_to_pi(phi - self.start_phase)
        r = np.sqrt(delta.dot(delta))
        longitudinal = self.direction * (phi - self.start_phase) * self.radius
        lateral = self.direction * (self.radius - r)
        return longitudinal, lateral
