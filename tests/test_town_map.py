"""The town builder: blocks join into connected maps, and bad specs fail naming the node or road."""

import numpy as np
import pytest

from semi_torchrl.envs.town_map import MapSpec, Node, Road, build_map, get_map
from semi_torchrl.envs.towns import TOWNS, get_town

TOWN_NAMES = sorted(TOWNS)


def _wrap(a: float) -> float:
    return float((a + np.pi) % (2 * np.pi) - np.pi)


@pytest.mark.parametrize("town", TOWN_NAMES)
def test_every_lane_continues_into_a_next_lane_without_a_gap_or_a_kink(town):
    tm = get_map(get_town(town).map_name)
    g = tm.network.graph
    kinks = []
    for a, tos in g.items():
        for b, lanes in tos.items():
            assert b in g and g[b], f"dead end after {a}->{b}"
            for i, lane in enumerate(lanes):
                end, h_end = lane.position(lane.length, 0), lane.heading_at(lane.length)
                starts = [(float(np.linalg.norm(n.position(0, 0) - end)), n) for ls in g[b].values() for n in ls]
                touching = [n for d, n in starts if d < 0.05]
                # every lane leads on (a turn leaves from the leftmost/rightmost lane only)
                assert touching, f"lane {(a, b, i)} ends {min(d for d, _ in starts):.2f} m from any next lane"
                kinks += [abs(_wrap(n.heading_at(0) - h_end)) for n in touching]
    # lanes meet heading the same way, except a merge/diverge taper's diagonals (a few degrees)
    assert np.degrees(max(kinks)) < 16.0


def test_turns_leave_from_the_outer_lanes_so_turning_cars_never_cross():
    tm = get_map("grid")
    g = tm.network.graph
    multi = 0
    for node in tm.spec.nodes:
        if node.kind != "junction":
            continue
        for a in [u for u in g if u.startswith(f"{node.name}<")]:
            for c, conns in g[a].items():
                h0, h1 = conns[0].heading_at(0), conns[0].heading_at(conns[0].length)
                if abs(_wrap(h1 - h0)) > 1.0:  # a turn
                    assert len(conns) == 1, f"turn {a}->{c} has {len(conns)} lanes"
                else:
                    multi += len(conns) > 1
    assert multi > 0  # straight on, every lane continues


@pytest.mark.parametrize("town", TOWN_NAMES)
def test_maps_are_strongly_connected_and_cached(town):
    tm = get_map(town)
    assert get_map(town) is tm  # built once per process
    nodes = list(tm.network.graph)
    start = nodes[0]
    for goal in nodes[1:: max(1, len(nodes) // 12)]:
        path = tm.shortest_path(start, goal)
        assert path[0] == start and path[-1] == goal
        assert tm.shortest_path(goal, start)[-1] == start
    assert tm.spawn_points.shape[0] == len(tm.spawn_index) > 50


def test_the_training_town_has_every_block_type():
    spec = get_map("central").spec
    kinds = {n.kind for n in spec.nodes}
    assert kinds == {"junction", "roundabout", "bend"}
    arms = {n.name: 0 for n in spec.nodes}
    for r in spec.roads:
        arms[r.a] += 1
        arms[r.b] += 1
    junction_arms = {arms[n.name] for n in spec.nodes if n.kind == "junction"}
    assert junction_arms == {3, 4}  # T and 4-way
    assert {r.lanes for r in spec.roads} >= {1, 2}
    assert any(r.wiggle > 0 for r in spec.roads) and any(r.width < 3.5 for r in spec.roads)
    lanes_at = {}
    for r in spec.roads:
        lanes_at.setdefault(r.a, set()).add(r.lanes)
        lanes_at.setdefault(r.b, set()).add(r.lanes)
    tapers = [n.name for n in spec.nodes if n.kind == "bend" and len(lanes_at[n.name]) > 1]
    assert tapers, "a merge/diverge taper"


def test_eval_towns_differ_in_layout():
    sig = {}
    for t in TOWN_NAMES:
        spec = get_map(t).spec
        sig[t] = (len(spec.nodes), sum(n.kind == "roundabout" for n in spec.nodes),
                  max(r.lanes for r in spec.roads), min(r.width for r in spec.roads))
    assert len(set(sig.values())) == len(sig)
    assert sig["roundabouts"][1] >= 2 and sig["grid"][2] >= 2 and sig["rural"][3] < 3.5


def _square(**road_kw):
    nodes = (Node("A", 0, 0, "bend"), Node("B", 100, 0, "bend"), Node("C", 100, 100, "bend"), Node("D", 0, 100, "bend"))
    roads = (Road("A", "B", **road_kw), Road("B", "C"), Road("C", "D"), Road("D", "A"))
    return nodes, roads


@pytest.mark.parametrize(
    "spec, match",
    [
        (MapSpec("x", _square()[0] + (Node("E", 50, 50, "bend"),), _square()[1] + (Road("A", "E"),)),
         "share an x or a y"),
        (MapSpec("x", _square()[0], _square()[1] + (Road("A", "Z"),)), "unknown node 'Z'"),
        (MapSpec("x", (_square()[0][0], Node("B", 100, 0, "junction")) + _square()[0][2:] + (Node("E", 200, 0, "bend"),),
                 _square()[1] + (Road("B", "E"),)), "'E' has 1 road"),
        (MapSpec("x", _square()[0], _square()[1][1:]), "dead end"),
        (MapSpec("x", _square()[0], (Road("A", "B", lanes=4),) + _square()[1][1:]), "lanes per direction"),
        (MapSpec("x", (Node("A", 0, 0, "bend"), Node("B", 20, 0, "bend"), Node("C", 20, 100, "bend"),
                       Node("D", 0, 100, "bend")), _square()[1]), "only"),
        (MapSpec("x", (Node("A", 0, 0, "roundabout"),) + _square()[0][1:], _square()[1]), "joins 3 or 4"),
        (MapSpec("x", (Node("A", 0, 0, "plaza"),) + _square()[0][1:], _square()[1]), "kind must be"),
    ],
)
def test_bad_specs_fail_naming_the_block(spec, match):
    with pytest.raises(ValueError, match=match):
        build_map(spec)


def test_a_loop_of_bends_is_refused_as_not_strongly_connected():
    # Four bends make a ring: each direction circles forever and never reaches the other one.
    with pytest.raises(ValueError, match="not strongly connected"):
        build_map(MapSpec("loop", *_square()))


def test_unreachable_destination_and_unknown_map_fail_clearly():
    tm = get_map("village")
    with pytest.raises(ValueError, match="unreachable"):
        tm.shortest_path(next(iter(tm.network.graph)), "nowhere")
    with pytest.raises(ValueError, match="unknown map"):
        get_map("atlantis")
