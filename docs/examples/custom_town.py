"""Add your own town: a map of nodes and roads, a traffic count, one ``register_town`` call.

Why a module: importing it registers the town, so the recipes and table2 can use it too
(``plugins=[custom_town]`` with this folder on ``PYTHONPATH`` or as the working directory):

    python docs/examples/custom_town.py                 # drive it with the expert, on 2 workers
    PYTHONPATH=docs/examples python recipes/evaluate.py plugins=[custom_town] expert=true towns=[ladder]

A node is a block at a grid position (``bend``, ``junction``, ``roundabout``); a road joins two
nodes on one axis. The map is built and checked at registration: every node needs 2-4 roads, and
every road must reach every other (a plain loop of bends fails: cars cannot turn round).
"""

from __future__ import annotations

from semi_torchrl import MapSpec, Node, Road, evaluate_policy, make_env, make_expert, register_town

LADDER = MapSpec(
    "ladder",
    nodes=(
        Node("A", 0, 0, "bend", size=14), Node("B", 120, 0, "junction", main_axis="EW"),
        Node("C", 240, 0, "bend", size=14), Node("D", 0, 110, "bend", size=14),
        Node("E", 120, 110, "junction", main_axis="EW"), Node("F", 240, 110, "bend", size=14),
    ),
    roads=tuple(Road(a, b, lanes=1, speed_kmh=30) for a, b in ("AB", "BC", "AD", "BE", "CF", "DE", "EF")),
)
TOWN = register_town(LADDER, traffic=6, description="Two T junctions on a 240 m ladder, 30 km/h.")


def main() -> list:
    env = make_env("ladder", seed=0, expert=True)
    frames = env.rollout(50, make_expert(env))
    print(f"ladder: the expert drove {frames.shape[0]} frames, BEV {tuple(frames['pixels'].shape[1:])}")
    # worker processes know the town too: registrations travel with the work
    results = evaluate_policy(None, method="expert", towns=["ladder"], num_routes=2, max_steps=60,
                              parallel=True, num_workers=2)
    for r in results:
        print(f"route {r.route}: {r.frames} frames, {r.distance_m:.0f} m, collided {r.collided}")
    return results


if __name__ == "__main__":
    main()
