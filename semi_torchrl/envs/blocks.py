"""Map blocks: the lane geometry of one road or one junction, on highway-env's own lanes.

A town (``envs/town_map.py``) is a set of *nodes* (junctions, roundabouts, bends, tapers) joined by
axis-aligned two-way *roads*, after MetaDrive's block-based maps (Straight, Curve, Roundabout,
T-intersection, Intersection, Ramp/Bottleneck). Every block here turns a node or a road into
``StraightLane``/``SineLane``/``CircularLane`` objects added to a ``RoadNetwork``, with lane
priorities for highway-env's ``RegulatedRoad`` (a lower priority yields). The lanes are
``envs/exact_lanes.py``'s subclasses: the same geometry and floats, cheaper coordinates.

Conventions (highway-env's world: x right, y *down* on screen): a direction is a heading ``h``
with unit vector ``(cos h, sin h)``; the right-hand side of a lane is ``right(h) = (-sin h,
cos h)``, which is highway-env's positive lateral coordinate. Traffic drives on the right:
lane ``i`` of a direction lies ``(i + 0.5)·width`` right of the road's centre line (lane 0 next to
the centre line, as highway-env numbers lanes). A node's *arm* points from the node along one
of the four axes; the arm boundary is ``half_size`` metres from the node centre. Lane-graph
nodes are strings: ``"A>B"`` starts the road from node A towards B (A's outgoing arm) and
``"B<A"`` ends it (B's incoming arm), so the road A→B is the network edge ``("A>B", "B<A")``
and a junction connector at B from A to C is ``("B<A", "B>C")``. Lanes inside a junction or a
roundabout carry ``lane.junction = True``; their ``priority`` decides who gives way there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, LineType
from highway_env.road.road import RoadNetwork

from semi_torchrl.envs.exact_lanes import ExactCircularLane, ExactSineLane, ExactStraightLane

N, C, S = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED
ARM_HEADINGS = {"E": 0.0, "S": np.pi / 2, "W": np.pi, "N": -np.pi / 2}
A_LAT_TRAFFIC = 2.0  # m/s², the lateral acceleration that sets a connector's speed limit
ROUNDABOUT_FILLET = 8.0  # m, radius of the entry/exit arcs tangent to approach and ring
JUNCTION_SPEED = 7.0  # m/s (25 km/h): crossing an unsignalised junction, even with priority

# RegulatedRoad priorities (a lower one yields when predicted paths conflict).
PRIO_MAIN, PRIO_MAIN_LEFT, PRIO_MINOR, PRIO_MINOR_LEFT = 3, 2, 1, 0
PRIO_RING, PRIO_ENTRY = 3, 0


def unit(h: float) -> np.ndarray:
    return np.array([np.cos(h), np.sin(h)])


def right(h: float) -> np.ndarray:
    return np.array([-np.sin(h), np.cos(h)])


def out_node(a: str, b: str) -> str:
    return f"{a}>{b}"


def in_node(b: str, a: str) -> str:
    return f"{b}<{a}"


def is_road(index: tuple) -> bool:
    """Whether a lane index lies on a road between blocks (not inside a junction or a ring)."""
    return ">" in index[0]


@dataclass(frozen=True)
class Arm:
    """One arm of a node: the road leaving/entering it along ``direction``."""

    direction: str  # "E" | "S" | "W" | "N"
    neighbour: str  # the node at the other end of the road
    lanes: int  # lanes per direction on that road
    width: float  # lane width of that road
    speed_limit: float  # m/s

    @property
    def heading(self) -> float:
        return ARM_HEADINGS[self.direction]


def _arc(center: np.ndarray, radius: float, phi0: float, phi1: float, clockwise: bool, **kw) -> ExactCircularLane:
    return ExactCircularLane(center, radius, phi0, phi1, clockwise=clockwise, line_types=[N, N], **kw)


def _turn_lane(
    p_in: np.ndarray, h_in: float, p_out: np.ndarray, h_out: float, width: float, limit: float, priority: int
) -> AbstractLane:
    """The lane from ``p_in`` (heading ``h_in``) to ``p_out`` (heading ``h_out``): straight or a 90° arc."""
    dh = float(np.angle(np.exp(1j * (h_out - h_in))))
    if abs(dh) < 1e-6:
        return ExactStraightLane(p_in, p_out, width=width, line_types=[N, N], speed_limit=min(limit, JUNCTION_SPEED),
                            priority=priority)
    if abs(abs(dh) - np.pi / 2) > 1e-6:
        raise ValueError(f"a junction turn must be straight or 90°, got {np.degrees(dh):.1f}°")
    cw = dh > 0  # a right turn increases the heading (y points down)
    radius = float(np.linalg.norm(p_out - p_in)) / np.sqrt(2)
    if cw:  # centre on the right: point = C - R·right(h)
        center, phi0 = p_in + radius * right(h_in), h_in - np.pi / 2
        phi1 = phi0 + np.pi / 2
    else:  # centre on the left: point = C + R·right(h)
        center, phi0 = p_in - radius * right(h_in), h_in + np.pi / 2
        phi1 = phi0 - np.pi / 2
    lim = min(limit, float(np.sqrt(A_LAT_TRAFFIC * radius)))
    return _arc(center, radius, phi0, phi1, cw, width=width, speed_limit=lim, priority=priority)


def _offset_turn(
    p_in: np.ndarray, h_in: float, p_out: np.ndarray, h_out: float, width: float, limit: float, priority: int
) -> list[AbstractLane]:
    """A 90° turn whose ends sit at different offsets: a straight stub plus a quarter circle.

    With more lanes coming in than going out, the stub comes first (along the approach);
    otherwise it follows the arc (along the exit), so both ends meet their roads exactly.
    """
    d = p_out - p_in
    fwd, lat = float(d @ unit(h_in)), float(abs(d @ right(h_in)))
    if fwd > lat:  # stub first
        mid = p_in + (fwd - lat) * unit(h_in)
        stub = ExactStraightLane(p_in, mid, width=width, line_types=[N, N], speed_limit=min(limit, JUNCTION_SPEED),
                            priority=priority)
        return [stub, _turn_lane(mid, h_in, p_out, h_out, width, limit, priority)]
    mid = p_out - (lat - fwd) * unit(h_out)
    stub = ExactStraightLane(mid, p_out, width=width, line_types=[N, N], speed_limit=min(limit, JUNCTION_SPEED),
                        priority=priority)
    return [_turn_lane(p_in, h_in, mid, h_out, width, limit, priority), stub]


def add_road(
    net: RoadNetwork,
    a: str,
    b: str,
    p_a: np.ndarray,
    p_b: np.ndarray,
    lanes: int,
    width: float,
    speed_limit: float,
    wiggle: float = 0.0,
    waves: int = 1,
) -> None:
    """A two-way road between arm ends ``p_a`` (of node a) and ``p_b``: ``lanes`` per direction.

    ``wiggle`` > 0 bends the centre line sideways by up to ``wiggle`` metres as
    ``wiggle/2·(1 − cos(2π·waves·s/L))`` (a ``SineLane`` on a shifted base line), so each end
    still meets the junction straight and centred.
    """
    for (u, v, p0, p1), sign in (((a, b, p_a, p_b), 1.0), ((b, a, p_b, p_a), -1.0)):
        h = float(np.arctan2(*(p1 - p0)[::-1]))
        length = float(np.linalg.norm(p1 - p0))
        for i in range(lanes):
            lines = [C if i == 0 else S, C if i == lanes - 1 else N]
            off = (i + 0.5) * width
            if wiggle > 0:
                amp = sign * wiggle / 2  # the reverse direction's right is the other side
                shift = right(h) * (off + amp)
                lane = ExactSineLane(
                    p0 + shift, p1 + shift, amp, 2 * np.pi * waves / length, -np.pi / 2,
                    width=width, line_types=lines, speed_limit=speed_limit, priority=PRIO_MAIN,
                )
            else:
                shift = right(h) * off
                lane = ExactStraightLane(
                    p0 + shift, p1 + shift, width=width, line_types=lines, speed_limit=speed_limit,
                    priority=PRIO_MAIN,
                )
            net.add_lane(out_node(u, v), in_node(v, u), lane)


def arm_point(center: np.ndarray, arm: Arm, half_size: float, incoming: bool, lane: int) -> tuple[np.ndarray, float]:
    """(position, heading) of lane ``lane`` where it crosses the arm boundary."""
    h = arm.heading + (np.pi if incoming else 0.0)
    p = center + half_size * unit(arm.heading) + (lane + 0.5) * arm.width * right(h)
    return p, h


def add_junction(
    net: RoadNetwork, name: str, center: np.ndarray, arms: list[Arm], half_size: float, main_axis: str
) -> None:
    """An unsignalised junction (4-way cross, T or a 2-arm bend/taper): every in-arm to every other arm.

    Roads along ``main_axis`` ("EW" or "NS") have priority; the others yield, and left turns yield
    to straight and right-turning traffic. Straight on, lane ``i`` continues into lane ``i``;
    left turns leave from the leftmost lane and right turns from the rightmost (so turning cars
    from neighbouring lanes never cross); where the lane counts differ, the extra lanes merge into
    or fan out of the outermost common lane (a bottleneck/ramp taper on a 2-arm straight node).
    """
    for arm_in in arms:
        main = arm_in.direction in main_axis
        for arm_out in arms:
            if arm_out is arm_in:
                continue
            limit = min(arm_in.speed_limit, arm_out.speed_limit)
            width = min(arm_in.width, arm_out.width)
            dh = float(np.angle(np.exp(1j * (arm_out.heading - arm_in.heading - np.pi))))
            left = dh < -1e-6
            prio = (PRIO_MAIN_LEFT if left else PRIO_MAIN) if main else (PRIO_MINOR_LEFT if left else PRIO_MINOR)
            if abs(dh) < 1e-6:
                pairs = [(i, min(i, arm_out.lanes - 1)) for i in range(arm_in.lanes)]
                pairs += [(arm_in.lanes - 1, j) for j in range(arm_in.lanes, arm_out.lanes)]
            elif len(arms) == 2:  # a bend: every lane follows the curve (concentric arcs)
                pairs = [(i, i) for i in range(min(arm_in.lanes, arm_out.lanes))]
            elif left:  # left turns from the leftmost lane only (lane 0, next to the centre line)
                pairs = [(0, 0)]
            else:  # right turns from the rightmost lane into the rightmost lane
                pairs = [(arm_in.lanes - 1, arm_out.lanes - 1)]
            for i, j in pairs:
                p_in, h_in = arm_point(center, arm_in, half_size, True, i)
                p_out, h_out = arm_point(center, arm_out, half_size, False, j)
                src, dst = in_node(name, arm_in.neighbour), out_node(name, arm_out.neighbour)
                if abs(dh) > 1e-6 and i != j:  # a right turn between roads of different widths
                    for k, part in enumerate(_offset_turn(p_in, h_in, p_out, h_out, width, limit, prio)):
                        part.junction = True
                        mid = f"{name}<{arm_in.neighbour}~{arm_out.neighbour}"
                        net.add_lane(src if k == 0 else mid, mid if k == 0 else dst, part)
                    continue
                if abs(dh) < 1e-6 and i != j:  # taper: a diagonal lane change across the node
                    lane = ExactStraightLane(p_in, p_out, width=width, line_types=[N, N], speed_limit=limit, priority=prio)
                elif abs(dh) < 1e-6 and len(arms) == 2:  # a straight taper is no junction: keep the limit
                    lane = ExactStraightLane(p_in, p_out, width=width, line_types=[N, N], speed_limit=limit, priority=prio)
                else:
                    lane = _turn_lane(p_in, h_in, p_out, h_out, width, limit, prio)
                lane.junction = True
                net.add_lane(src, dst, lane)


def roundabout_half_size(radius: float, ring_lanes: int, ring_width: float, arm_width: float, fillet: float) -> float:
    """Distance from the centre at which the approach roads meet the entry/exit fillets."""
    r_outer = radius + (ring_lanes - 1) * ring_width
    d = 0.5 * arm_width
    return float(np.sqrt((r_outer + fillet) ** 2 - (d + fillet) ** 2))


def add_roundabout(
    net: RoadNetwork,
    name: str,
    center: np.ndarray,
    arms: list[Arm],
    radius: float,
    ring_lanes: int,
    ring_width: float,
    speed_limit: float,
    fillet: float,
) -> float:
    """A roundabout driven anticlockwise on screen (right-hand traffic), entries yielding to the ring.

    Each arm's first lane joins the outermost ring lane by a circular fillet tangent to both (so
    the lanes meet without a kink) and leaves it the same way. Returns the arm half-size.
    """
    half = 0.0
    ring_pts: list[tuple[float, str]] = []  # (angle on the ring, ring node), in driving order
    for arm in arms:
        if arm.lanes != 1:
            raise ValueError(
                f"roundabout {name!r}: the road towards {arm.neighbour!r} has {arm.lanes} lanes per "
                "direction; roundabout arms take 1"
            )
        d = 0.5 * arm.width
        t = roundabout_half_size(radius, ring_lanes, ring_width, arm.width, fillet)
        half = max(half, t)
        u, h_out = unit(arm.heading), arm.heading
        h_in = h_out + np.pi
        # Entry: a right turn from the approach onto the ring, centre right of the approach lane.
        c_in = center + t * u + (d + fillet) * right(h_in)
        phi0 = h_in - np.pi / 2
        phi1 = float(np.arctan2(*(center - c_in)[::-1]))
        phi1 = phi0 + (phi1 - phi0) % (2 * np.pi)
        entry = _arc(c_in, fillet, phi0, phi1, True, width=arm.width, speed_limit=min(speed_limit, arm.speed_limit),
                     priority=PRIO_ENTRY)
        ring_in = float(np.arctan2(*(c_in - center)[::-1]))
        # Exit: a right turn from the ring onto the departing lane.
        c_out = center + t * u + (d + fillet) * right(h_out)
        psi1 = h_out - np.pi / 2
        psi0 = float(np.arctan2(*(center - c_out)[::-1]))
        psi0 = psi1 - (psi1 - psi0) % (2 * np.pi)
        exit_ = _arc(c_out, fillet, psi0, psi1, True, width=arm.width, speed_limit=min(speed_limit, arm.speed_limit),
                     priority=PRIO_RING)
        ring_out = float(np.arctan2(*(c_out - center)[::-1]))
        entry.junction = exit_.junction = True
        e_node, x_node = f"{name}@e{arm.direction}", f"{name}@x{arm.direction}"
        net.add_lane(in_node(name, arm.neighbour), e_node, entry)
        net.add_lane(x_node, out_node(name, arm.neighbour), exit_)
        ring_pts += [(ring_out, x_node), (ring_in, e_node)]
    # The ring runs with decreasing angle (anticlockwise on screen); join its nodes in that order.
    ring_pts.sort(key=lambda p: -p[0])
    for k, (ang, node) in enumerate(ring_pts):
        ang_next, node_next = ring_pts[(k + 1) % len(ring_pts)]
        sweep = (ang - ang_next) % (2 * np.pi)
        for j in range(ring_lanes):
            lines = [C if j == 0 else S, C if j == ring_lanes - 1 else N]
            lane = ExactCircularLane(
                center, radius + j * ring_width, ang, ang - sweep, clockwise=False, width=ring_width,
                line_types=lines, speed_limit=speed_limit, priority=PRIO_RING,
            )
            lane.junction = True
            net.add_lane(node, node_next, lane)
    return half
