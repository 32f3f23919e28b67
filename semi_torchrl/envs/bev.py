"""Ego-centred, heading-up semantic bird's-eye view (BEV) rasteriser (paper Fig. 1a).

highway-env's own renderer is world-aligned, anti-aliased and not semantic, so the BEV is
rasterised here instead, in the paper's colour code: road surface, lane markings, the planned
route in blue, the ego in red and the other vehicles in green.

Design (why it is fast): everything static (road surface, markings) is rasterised *once per map*
into a world-aligned class grid; the planned route into a second world grid once per route.
A frame then only rotates the fixed BEV pixel grid into the world (one affine map of H·W
points), looks the two grids up by integer indexing, and draws the few vehicles as oriented
rectangles, vectorised over vehicles × pixels. No Python loop runs over pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, SineLane, StraightLane

# Semantic classes, in drawing order (a later class overwrites an earlier one).
BACKGROUND, ROAD, ROUTE, MARKING, VEHICLE, EGO, BRAKE_LIGHT = range(7)
CLASS_NAMES = ("background", "road", "route", "marking", "vehicle", "ego", "brake_light")
PALETTE = np.array(
    [
        (0, 0, 0),  # background
        (80, 80, 80),  # road surface: grey
        (0, 0, 255),  # planned route: blue (paper Fig. 1a)
        (255, 255, 255),  # lane markings: white
        (0, 255, 0),  # other vehicles: green
        (255, 0, 0),  # ego: red
        (255, 255, 0),  # confounder: the ego's brake light, yellow
    ],
    dtype=np.uint8,
)
COLOURS = dict(zip(CLASS_NAMES, (tuple(int(c) for c in rgb) for rgb in PALETTE), strict=True))

STRIPE_ON, STRIPE_PERIOD = 3.0, 6.0  # dashed markings: 3 m painted, 3 m gap
MARKING_WIDTH = 0.3  # m


def lane_points(lane: AbstractLane, s: np.ndarray, lat: np.ndarray) -> np.ndarray:
    """World positions of lane coordinates ``(s, lat)``, broadcast, shape ``[..., 2]``.

    Vectorised for highway-env's straight, sine and circular lanes (the ones its scenarios
    use); any other lane type falls back to its scalar ``position`` method.
    """
    s, lat = np.broadcast_arrays(np.asarray(s, float), np.asarray(lat, float))
    if isinstance(lane, SineLane):
        lat = lat + lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
    if isinstance(lane, StraightLane):
        return lane.start + s[..., None] * lane.direction + lat[..., None] * lane.direction_lateral
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        r = lane.radius - lat * lane.direction
        return lane.center + r[..., None] * np.stack([np.cos(phi), np.sin(phi)], -1)
    flat = [lane.position(a, b) for a, b in zip(s.ravel(), lat.ravel(), strict=True)]
    return np.asarray(flat, float).reshape(*s.shape, 2)


@dataclass
class WorldGrid:
    """A world-aligned class raster: ``cells[i, j]`` covers x ∈ x0 + i·res, y ∈ y0 + j·res."""

    origin: np.ndarray  # (x0, y0)
    resolution: float
    cells: np.ndarray  # uint8 [nx, ny]

    def __post_init__(self) -> None:
        # ``cells`` becomes a view of a flat buffer with one 0 after the last cell, so a lookup
        # is one ``take`` with -1 (the 0) for points outside the grid; painting the view paints it.
        self._flat = np.zeros(self.cells.size + 1, np.uint8)
        self._flat[:-1] = self.cells.ravel()
        self.cells = self._flat[:-1].reshape(self.cells.shape)

    def __getstate__(self) -> dict:
        return {"origin": self.origin, "resolution": self.resolution, "cells": np.array(self.cells)}

    def __setstate__(self, state: dict) -> None:  # a copy keeps ``cells`` a view of its buffer
        self.__dict__.update(state)
        self.__post_init__()

    def paint(self, points: np.ndarray, value: int) -> None:
        """Set every cell containing one of ``points`` (``[..., 2]``) to ``value``."""
        idx = np.floor((points.reshape(-1, 2) - self.origin) / self.resolution).astype(np.int64)
        ok = (idx >= 0).all(1) & (idx[:, 0] < self.cells.shape[0]) & (idx[:, 1] < self.cells.shape[1])
        self.cells[idx[ok, 0], idx[ok, 1]] = value

    def lookup(self, points: np.ndarray) -> np.ndarray:
        """Class of the cell under each point (``[..., 2]``); 0 outside the grid."""
        return self.take(self.flat_index(points))

    def flat_index(self, points: np.ndarray) -> np.ndarray:
        """Index into ``cells.ravel()`` of the cell under each point, -1 outside the grid (a grid
        of the same origin, resolution and shape, as the route's, shares it: one index, two takes)."""
        idx = np.floor((points - self.origin) / self.resolution).astype(np.int64)
        nx, ny = self.cells.shape
        ok = (idx[..., 0] >= 0) & (idx[..., 0] < nx) & (idx[..., 1] >= 0) & (idx[..., 1] < ny)
        return np.where(ok, idx[..., 0] * ny + idx[..., 1], -1)

    def take(self, flat: np.ndarray) -> np.ndarray:
        """The classes at ``flat_index`` indices, 0 where it is -1."""
        return self._flat.take(flat)


def _lane_surface_points(lane: AbstractLane, step: float, lat_half: float | None = None):
    length = max(float(lane.length), step)
    s = np.arange(0.0, length + step, step)
    half = lane.width_at(0) / 2 if lat_half is None else lat_half
    lat = np.arange(-half, half + 1e-9, step)
    return lane_points(lane, s[:, None], lat[None, :])


def _empty_grid(lanes: Sequence[AbstractLane], resolution: float, margin: float = 8.0) -> WorldGrid:
    pts = np.concatenate(
        [_lane_surface_points(lane, 1.0).reshape(-1, 2) for lane in lanes], axis=0
    )
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    shape = np.ceil((hi - lo) / resolution).astype(int) + 1
    if shape.prod() > 64_000_000:
        raise ValueError(
            f"map of {hi - lo} m at {resolution} m/cell needs {shape.prod()} cells (> 64M); "
            "use a coarser bev resolution"
        )
    return WorldGrid(lo, resolution, np.zeros(tuple(shape), np.uint8))


def rasterise_map(lanes: Sequence[AbstractLane], resolution: float) -> WorldGrid:
    """Road surface and lane markings of a whole road network, once per map."""
    grid = _empty_grid(lanes, resolution)
    step = resolution / 2
    for lane in lanes:
        grid.paint(_lane_surface_points(lane, step), ROAD)
    for lane in lanes:
        length = max(float(lane.length), step)
        s = np.arange(0.0, length + step, step)
        dashed = np.mod(s, STRIPE_PERIOD) < STRIPE_ON
        for side in (0, 1):
            kind = lane.line_types[side]
            if kind == LineType.NONE:
                continue
            keep = dashed if kind == LineType.STRIPED else np.ones_like(dashed)
            w = lane.width_at(0)
            lat = (side - 0.5) * w + np.arange(-MARKING_WIDTH / 2, MARKING_WIDTH / 2 + 1e-9, step)
            grid.paint(lane_points(lane, s[keep, None], lat[None, :]), MARKING)
    return grid


def rasterise_route(template: WorldGrid, route_lanes: Sequence[AbstractLane]) -> WorldGrid:
    """The planned route's lanes painted on a grid shaped like the map's (once per route)."""
    grid = WorldGrid(template.origin, template.resolution, np.zeros_like(template.cells))
    for lane in route_lanes:
        grid.paint(_lane_surface_points(lane, template.resolution / 2), ROUTE)
    return grid


def check_bev_options(size: int, meters_per_pixel: float, ego_row_fraction: float) -> None:
    """Refuse a BEV geometry outside the supported range, naming the value."""
    if not isinstance(size, int | np.integer) or not 16 <= size <= 512:
        raise ValueError(f"bev size must be an int in [16, 512], got {size!r}")
    if not isinstance(meters_per_pixel, int | float) or not 0.05 <= meters_per_pixel <= 5.0:
        raise ValueError(f"meters_per_pixel must be in [0.05, 5], got {meters_per_pixel!r}")
    if not isinstance(ego_row_fraction, int | float) or not 0.0 < ego_row_fraction < 1.0:
        raise ValueError(f"ego_row_fraction must be in (0, 1), got {ego_row_fraction!r}")


def static_resolution(meters_per_pixel: float) -> float:
    """World-grid resolution for a BEV at ``meters_per_pixel``: finer, so markings survive the lookup."""
    return min(0.5, float(meters_per_pixel) / 1.5)


@dataclass
class VehicleBox:
    """Pose and size of a vehicle, in world coordinates (m, rad)."""

    x: float
    y: float
    heading: float
    length: float
    width: float


class BEVRasteriser:
    """Draws the ego-centred, heading-up BEV of one map.

    Args:
        lanes: every lane of the road network (the static layers are built from them once).
        size: image height = width in pixels.
        meters_per_pixel: ground resolution; the view spans ``size · meters_per_pixel`` metres.
        ego_row_fraction: the ego's centre sits at this fraction of the height from the top, so
            most of the view lies ahead (0.75: three quarters of the image is in front).
    """

    def __init__(
        self,
        lanes: Sequence[AbstractLane],
        size: int = 64,
        meters_per_pixel: float = 0.75,
        ego_row_fraction: float = 0.75,
        static: WorldGrid | None = None,
    ) -> None:
        check_bev_options(size, meters_per_pixel, ego_row_fraction)
        self.size, self.mpp = int(size), float(meters_per_pixel)
        self.ego_row = ego_row_fraction * size
        # World grid a bit finer than the image so markings survive the lookup.
        res = static_resolution(self.mpp)
        if static is not None and abs(static.resolution - res) > 1e-9:
            raise ValueError(f"static grid at {static.resolution} m/cell, expected {res} for {self.mpp} m/px")
        self.static = static if static is not None else rasterise_map(lanes, resolution=res)
        self.route: WorldGrid | None = None
        rows = np.arange(size) + 0.5
        cols = np.arange(size) + 0.5
        # Ego frame: forward (up in the image) and right, in metres, per pixel centre.
        self.forward = np.broadcast_to(((self.ego_row - rows) * self.mpp)[:, None], (size, size))
        self.right = np.broadcast_to(((cols - size / 2) * self.mpp)[None, :], (size, size))
        self._f_lo, self._f_hi = float(self.forward.min()), float(self.forward.max())
        self._r_lo, self._r_hi = float(self.right.min()), float(self.right.max())
        self._palette_t = np.ascontiguousarray(PALETTE.T)  # [3, classes]: one take per channel
        self._ego_cache: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = {}

    def set_route(self, route_lanes: Sequence[AbstractLane]) -> None:
        """Rasterise the planned route (call on reset and whenever the route changes).

        Only the lanes passed are drawn, so a caller with a long route passes the stretch
        around the ego (a road visited again later must not show blue now).
        """
        if self.route is None:
            self.route = rasterise_route(self.static, route_lanes)
            self._route_box = self._box_of(route_lanes)
            return
        self.route.cells[self._route_box] = 0  # clear the previous stretch only
        for lane in route_lanes:
            self.route.paint(_lane_surface_points(lane, self.route.resolution / 2), ROUTE)
        self._route_box = self._box_of(route_lanes)

    def _box_of(self, route_lanes: Sequence[AbstractLane]) -> tuple[slice, slice]:
        pts = np.concatenate([_lane_surface_points(lane, 2.0).reshape(-1, 2) for lane in route_lanes])
        lo = np.floor((pts.min(0) - 4.0 - self.route.origin) / self.route.resolution).astype(int)
        hi = np.ceil((pts.max(0) + 4.0 - self.route.origin) / self.route.resolution).astype(int)
        lo = np.maximum(lo, 0)
        return slice(lo[0], max(lo[0], hi[0])), slice(lo[1], max(lo[1], hi[1]))

    def world_points(self, x: float, y: float, heading: float) -> np.ndarray:
        """World position of every pixel centre for an ego pose, ``[H, W, 2]``."""
        c, s = np.cos(heading), np.sin(heading)
        # forward = (cos h, sin h); right = (-sin h, cos h) (highway-env's y axis points down).
        wx = x + self.forward * c - self.right * s
        wy = y + self.forward * s + self.right * c
        return np.stack([wx, wy], -1)

    def _boxes_mask(self, ego: VehicleBox, boxes: Sequence[VehicleBox]) -> np.ndarray:
        if not boxes:
            return np.zeros((self.size, self.size), bool)
        b = np.array([(v.x, v.y, v.heading, v.length, v.width) for v in boxes], float)
        c, s = np.cos(ego.heading), np.sin(ego.heading)
        dx, dy = b[:, 0] - ego.x, b[:, 1] - ego.y
        f = dx * c + dy * s
        r = -dx * s + dy * c
        # Only a car whose body can reach a pixel centre: its centre within its half-diagonal of
        # the image's rectangle (a car outside adds no pixel, so the mask is the same).
        reach = np.hypot(b[:, 3], b[:, 4]) / 2 + 1e-6
        near = ((f >= self._f_lo - reach) & (f <= self._f_hi + reach)
                & (r >= self._r_lo - reach) & (r <= self._r_hi + reach))
        if not near.any():
            return np.zeros((self.size, self.size), bool)
        f, r, b = f[near], r[near], b[near]
        dh = b[:, 2] - ego.heading
        df = self.forward[None] - f[:, None, None]
        dr = self.right[None] - r[:, None, None]
        cd, sd = np.cos(dh)[:, None, None], np.sin(dh)[:, None, None]
        along = df * cd + dr * sd
        across = -df * sd + dr * cd
        inside = (np.abs(along) <= b[:, 3, None, None] / 2) & (
            np.abs(across) <= b[:, 4, None, None] / 2
        )
        return inside.any(0)

    def classes(
        self, ego: VehicleBox, others: Sequence[VehicleBox], brake_light: bool = False
    ) -> np.ndarray:
        """Semantic class per pixel, uint8 ``[H, W]`` (values index :data:`PALETTE`)."""
        flat = self.static.flat_index(self.world_points(ego.x, ego.y, ego.heading))
        cls = self.static.take(flat)
        if self.route is not None:
            on_route = (self.route.take(flat) == ROUTE) & (cls == ROAD)
            cls[on_route] = ROUTE
        cls[self._boxes_mask(ego, others)] = VEHICLE
        ego_px, light = self._ego_masks(ego.length, ego.width)
        cls[ego_px] = EGO
        if brake_light:
            cls[light] = BRAKE_LIGHT
        return cls

    def _ego_masks(self, length: float, width: float) -> tuple[np.ndarray, np.ndarray]:
        """The ego's pixels and its brake light's, fixed for a car size (the ego sits still in
        its own view), so computed once per size."""
        key = (float(length), float(width))
        if key not in self._ego_cache:
            half_l, half_w = length / 2, width / 2
            ego_px = (np.abs(self.forward) <= half_l) & (np.abs(self.right) <= half_w)
            depth = max(1.0, 2 * self.mpp)
            light = (
                (self.forward < -half_l + 1e-9)
                & (self.forward >= -half_l - depth)
                & (np.abs(self.right) <= half_w + self.mpp)
            )
            self._ego_cache[key] = (ego_px, light)
        return self._ego_cache[key]

    def render(
        self, ego: VehicleBox, others: Sequence[VehicleBox], brake_light: bool = False
    ) -> np.ndarray:
        """The BEV image, uint8 ``[3, H, W]`` (channels first, as TorchRL pixels)."""
        return self._palette_t.take(self.classes(ego, others, brake_light), axis=1)
