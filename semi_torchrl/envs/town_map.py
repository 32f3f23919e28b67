"""Town maps: nodes and two-way roads composed into one connected highway-env ``RoadNetwork``.

A :class:`MapSpec` lists *nodes* (a junction: 4-way cross or T; a roundabout; a bend: a curve
or, between two roads of different lane counts, a merge/diverge taper) and *roads* between two
nodes on one axis (straight, or wiggling as a ``SineLane``; 1–3 lanes per direction; a lane
width and a speed limit each). :func:`build_map` checks the spec, builds every block
(``envs/blocks.py``) and verifies the lane graph: every lane continues (no dead end) and every
road can reach every other (strongly connected), so a route can chain random destinations for
as long as a test lasts. Bad specs fail here, naming the node or road.

Maps are built once per process and cached (:func:`get_map`): building one costs ~10–50 ms
plus the BEV's static raster, and every env of a town shares the same object (read-only).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from functools import cache

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import RoadNetwork

from semi_torchrl.envs import blocks
from semi_torchrl.envs.blocks import Arm, in_node, out_node

KMH = 1 / 3.6
NODE_KINDS = ("junction", "roundabout", "bend")


@dataclass(frozen=True)
class Node:
    """A block at a grid position (m). ``size`` is the half-size of a junction/bend (0: automatic)."""

    name: str
    x: float
    y: float
    kind: str = "junction"
    main_axis: str = "EW"  # junction: the priority road's axis
    size: float = 0.0
    radius: float = 14.0  # roundabout: inner ring lane radius
    ring_lanes: int = 1


@dataclass(frozen=True)
class Road:
    """A two-way road between two nodes that share an x or a y coordinate."""

    a: str
    b: str
    lanes: int = 1
    width: float = 3.5
    speed_kmh: float = 40.0
    wiggle: float = 0.0  # m of sideways bend (0: straight)
    waves: int = 1


@dataclass(frozen=True)
class MapSpec:
    """A town's layout: its nodes (blocks at grid positions) and the two-way roads between them.

    Checked when built (:func:`build_map`, which ``register_town`` calls): every node joins
    2-4 roads, roads run on one axis between two nodes, and every road reaches every other.
    """

    name: str
    nodes: tuple[Node, ...]
    roads: tuple[Road, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"map name must be an identifier-like str (e.g. 'my_town'), got {self.name!r}")
        # lists from a user's module compare and pickle like the tuples of envs/maps.py
        object.__setattr__(self, "nodes", tuple(self.nodes))
        object.__setattr__(self, "roads", tuple(self.roads))


@dataclass
class TownMap:
    """A built map: the network plus what routes and traffic need, read-only after build."""

    spec: MapSpec
    network: RoadNetwork
    lanes: list[AbstractLane]
    road_edges: list[tuple[str, str]]  # the spec's roads as network edges, both directions
    successors: dict[str, list[str]] = field(default_factory=dict)
    spawn_points: np.ndarray | None = None  # [P, 2] world positions along road lanes
    spawn_index: list[tuple[str, str, int, float]] = field(default_factory=list)  # (from, to, id, s)

    def edge_length(self, a: str, b: str) -> float:
        return float(self.network.graph[a][b][0].length)

    def shortest_path(self, start: str, goal: str) -> list[str]:
        """Lane-graph nodes from ``start`` to ``goal`` (Dijkstra on lane length)."""
        dist, prev, heap = {start: 0.0}, {}, [(0.0, start)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == goal:
                break
            if d > dist[u]:
                continue
            for v in self.successors.get(u, []):
                nd = d + self.edge_length(u, v)
                if nd < dist.get(v, np.inf):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        if goal not in dist:
            raise ValueError(f"map {self.spec.name!r}: destination {goal!r} is unreachable from {start!r}")
        path = [goal]
        while path[-1] != start:
            path.append(prev[path[-1]])
        return path[::-1]


def _direction(p: Node, q: Node) -> str:
    dx, dy = q.x - p.x, q.y - p.y
    if abs(dx) > 1e-9 and abs(dy) > 1e-9:
        raise ValueError(
            f"road {p.name}-{q.name}: nodes must share an x or a y coordinate (roads are axis-aligned), "
            f"got ({p.x}, {p.y}) and ({q.x}, {q.y})"
        )
    if abs(dx) < 1e-9 and abs(dy) < 1e-9:
        raise ValueError(f"road {p.name}-{q.name}: both nodes are at ({p.x}, {p.y})")
    if abs(dx) > 1e-9:
        return "E" if dx > 0 else "W"
    return "S" if dy > 0 else "N"


def _arms(spec: MapSpec) -> dict[str, list[Arm]]:
    nodes = {n.name: n for n in spec.nodes}
    if len(nodes) != len(spec.nodes):
        raise ValueError(f"map {spec.name!r}: duplicate node names")
    arms: dict[str, list[Arm]] = {n: [] for n in nodes}
    for r in spec.roads:
        for end in (r.a, r.b):
            if end not in nodes:
                raise ValueError(f"map {spec.name!r}: road {r.a}-{r.b} names unknown node {end!r}; nodes: {sorted(nodes)}")
        if not 1 <= r.lanes <= 3:
            raise ValueError(f"road {r.a}-{r.b}: lanes per direction must be 1, 2 or 3, got {r.lanes}")
        if not 2.5 <= r.width <= 4.5 or not 10 <= r.speed_kmh <= 90:
            raise ValueError(f"road {r.a}-{r.b}: width {r.width} m must be in [2.5, 4.5], speed {r.speed_kmh} km/h in [10, 90]")
        for p, q in ((r.a, r.b), (r.b, r.a)):
            d = _direction(nodes[p], nodes[q])
            if any(arm.direction == d for arm in arms[p]):
                raise ValueError(f"node {p!r} has two roads leaving it to the {d} (second: {p}-{q})")
            arms[p].append(Arm(d, q, r.lanes, r.width, r.speed_kmh * KMH))
    for n in spec.nodes:
        k = len(arms[n.name])
        if n.kind not in NODE_KINDS:
            raise ValueError(f"node {n.name!r}: kind must be one of {NODE_KINDS}, got {n.kind!r}")
        if k < 2:
            raise ValueError(f"node {n.name!r} has {k} road(s): a dead end (every node needs at least 2)")
        if n.kind == "bend" and k != 2:
            raise ValueError(f"node {n.name!r}: a bend joins exactly 2 roads, got {k}")
        if n.kind in ("junction", "roundabout") and k < 3:
            raise ValueError(f"node {n.name!r}: a {n.kind} joins 3 or 4 roads, got {k} (use kind='bend')")
        taper = n.kind == "bend" and {a.direction for a in arms[n.name]} in ({"E", "W"}, {"N", "S"})
        if not taper and len({a.width for a in arms[n.name]}) > 1:
            raise ValueError(f"node {n.name!r} joins roads of different lane widths {sorted({a.width for a in arms[n.name]})}")
    return arms


def _half_size(node: Node, arms: list[Arm]) -> float:
    if node.kind == "roundabout":
        w = arms[0].width
        return blocks.roundabout_half_size(node.radius, node.ring_lanes, w, w, fillet=blocks.ROUNDABOUT_FILLET)
    if node.size > 0:
        return node.size
    n, w = max(a.lanes for a in arms), arms[0].width
    return n * w + 9.0


def _check_lengths(spec: MapSpec, half: dict[str, float]) -> None:
    nodes = {n.name: n for n in spec.nodes}
    for r in spec.roads:
        p, q = nodes[r.a], nodes[r.b]
        length = abs(q.x - p.x) + abs(q.y - p.y) - half[r.a] - half[r.b]
        if length < 15.0:
            raise ValueError(
                f"road {r.a}-{r.b}: only {length:.1f} m between the blocks' edges (half-sizes "
                f"{half[r.a]:.1f} and {half[r.b]:.1f} m); move the nodes apart (≥ 15 m)"
            )


def _verify_graph(tm: TownMap) -> None:
    """Every lane continues (no dead end) and every road reaches every other one."""
    g = tm.network.graph
    succ = {u: list(vs) for u, vs in g.items()}
    for u, vs in g.items():
        for v in vs:
            if v not in g or not g[v]:
                raise ValueError(f"map {tm.spec.name!r}: lanes {u}->{v} end in a dead end (nothing leaves {v!r})")
    nodes = list(succ)

    def reach(adj: dict[str, list[str]], s: str) -> set[str]:
        seen, todo = {s}, [s]
        while todo:
            for v in adj.get(todo.pop(), []):
                if v not in seen:
                    seen.add(v)
                    todo.append(v)
        return seen

    pred: dict[str, list[str]] = {}
    for u, vs in succ.items():
        for v in vs:
            pred.setdefault(v, []).append(u)
    fwd, bwd = reach(succ, nodes[0]), reach(pred, nodes[0])
    missing = sorted(set(nodes) - (fwd & bwd))
    if missing:
        raise ValueError(
            f"map {tm.spec.name!r}: the lane graph is not strongly connected; unreachable or "
            f"inescapable lane nodes: {missing[:6]}{' …' if len(missing) > 6 else ''}"
        )
    tm.successors = succ


def build_map(spec: MapSpec) -> TownMap:
    """Check ``spec``, build its lanes into a ``RoadNetwork`` and verify the lane graph."""
    arms = _arms(spec)
    nodes = {n.name: n for n in spec.nodes}
    half = {n.name: _half_size(n, arms[n.name]) for n in spec.nodes}
    _check_lengths(spec, half)
    net = RoadNetwork()
    for r in spec.roads:
        p, q = nodes[r.a], nodes[r.b]
        d = _direction(p, q)
        u = blocks.unit(blocks.ARM_HEADINGS[d])
        pa = np.array([p.x, p.y]) + half[r.a] * u
        pb = np.array([q.x, q.y]) - half[r.b] * u
        blocks.add_road(net, r.a, r.b, pa, pb, r.lanes, r.width, r.speed_kmh * KMH, r.wiggle, r.waves)
    for n in spec.nodes:
        center = np.array([n.x, n.y])
        if n.kind == "roundabout":
            limit = min(a.speed_limit for a in arms[n.name])
            blocks.add_roundabout(
                net, n.name, center, arms[n.name], n.radius, n.ring_lanes, arms[n.name][0].width,
                min(limit, float(np.sqrt(blocks.A_LAT_TRAFFIC * n.radius))), fillet=blocks.ROUNDABOUT_FILLET,
            )
        else:
            blocks.add_junction(net, n.name, center, arms[n.name], half[n.name], n.main_axis)
    lanes = [lane for tos in net.graph.values() for ls in tos.values() for lane in ls]
    edges = [(out_node(r.a, r.b), in_node(r.b, r.a)) for r in spec.roads]
    edges += [(out_node(r.b, r.a), in_node(r.a, r.b)) for r in spec.roads]
    tm = TownMap(spec, net, lanes, edges)
    _verify_graph(tm)
    pts, idx = [], []
    for a, b in edges:
        for i, lane in enumerate(net.graph[a][b]):
            for s in np.arange(8.0, lane.length - 8.0, 4.0):
                pts.append(lane.position(float(s), 0.0))
                idx.append((a, b, i, float(s)))
    tm.spawn_points, tm.spawn_index = np.asarray(pts, float).reshape(-1, 2), idx
    return tm


_SPECS: dict[str, MapSpec] = {}


def register_map(spec: MapSpec) -> None:
    """Make ``spec`` known to :func:`get_map` by its name (towns register theirs: ``register_town``)."""
    if spec.name in _SPECS and _SPECS[spec.name] != spec:
        # get_map and the BEV cache built maps by name: a second spec would never be seen
        raise ValueError(f"map {spec.name!r} is already registered with another spec")
    _SPECS[spec.name] = spec


def map_spec(name: str) -> MapSpec:
    """The registered spec called ``name``."""
    if name not in _SPECS:
        raise ValueError(f"unknown map {name!r}; maps: {sorted(_SPECS)}")
    return _SPECS[name]


@cache
def get_map(name: str) -> TownMap:
    """The built map ``name`` (built once per process, then shared)."""
    if name not in _SPECS:
        raise ValueError(f"unknown map {name!r}; maps: {sorted(_SPECS)}")
    return build_map(_SPECS[name])
