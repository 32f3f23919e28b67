"""The five town maps, after the paper's choice of CARLA towns (§4.2, §5.1).

One urban driving regime everywhere (speed limits 30–50 km/h), different layouts:

* ``central``   — the training town, the richest one (like CARLA Town03): every block type:
  bends, T and 4-way junctions, a roundabout, 1- and 2-lane roads, a 1→2-lane taper
  (merge/diverge), sine-wiggling roads and a loop of narrow rural road.
* ``village``   — small and simple: one loop with two T junctions, single-lane roads.
* ``roundabouts`` — three roundabouts plus two large junctions, one with 2-lane roads.
* ``grid``      — a multi-lane grid (2 lanes per direction, 3 on the central avenue) of cross and
  T junctions.
* ``rural``     — long narrow (3 m) wiggling roads, two T junctions, little traffic.

Coordinates are metres in highway-env's frame (x right, y down on screen).
"""

from __future__ import annotations

from semi_torchrl.envs.town_map import MapSpec, Node, Road, register_map

CENTRAL = MapSpec(
    "central",
    nodes=(
        Node("A", 0, 0, "bend", size=18),
        Node("B", 170, 0, "junction", main_axis="EW"),
        Node("C", 340, 0, "bend", size=18),
        Node("T1", 340, 85, "bend", size=20),  # taper: 1 lane north of it, 2 lanes south
        Node("D", 0, 170, "junction", main_axis="NS"),
        Node("E", 170, 170, "roundabout", radius=15),
        Node("F", 340, 170, "junction", main_axis="NS", size=14),
        Node("K", 500, 170, "bend", size=16),
        Node("G", 0, 340, "junction", main_axis="NS"),
        Node("H", 170, 340, "junction", main_axis="EW"),
        Node("I", 340, 340, "junction", main_axis="NS", size=14),
        Node("L", 500, 340, "bend", size=16),
        Node("P", 340, 420, "bend", size=20),  # taper: urban 3.5 m lane to rural 3.0 m lane
        Node("S1", 0, 420, "bend", size=20),
        Node("Q", 340, 760, "bend", size=20),  # a long rural loop: the 50 km/h regime of the test towns
        Node("R", 0, 760, "bend", size=20),
    ),
    roads=(
        Road("A", "B", 1, speed_kmh=40),
        Road("B", "C", 1, speed_kmh=40, wiggle=4.0),
        Road("A", "D", 1, speed_kmh=30),
        Road("B", "E", 1, speed_kmh=40),
        Road("C", "T1", 1, speed_kmh=40),
        Road("T1", "F", 2, speed_kmh=50),
        Road("D", "E", 1, speed_kmh=40),
        Road("E", "F", 1, speed_kmh=40),
        Road("F", "K", 2, speed_kmh=50),
        Road("K", "L", 2, speed_kmh=50),
        Road("D", "G", 1, speed_kmh=40),
        Road("E", "H", 1, speed_kmh=40),
        Road("F", "I", 2, speed_kmh=50),
        Road("G", "H", 1, speed_kmh=40, wiggle=3.0),
        Road("H", "I", 1, speed_kmh=40),
        Road("I", "L", 2, speed_kmh=50),
        Road("I", "P", 1, speed_kmh=40),
        Road("G", "S1", 1, speed_kmh=40),
        Road("P", "Q", 1, width=3.0, speed_kmh=50, wiggle=6.0, waves=2),
        Road("Q", "R", 1, width=3.0, speed_kmh=50, wiggle=5.0, waves=2),
        Road("R", "S1", 1, width=3.0, speed_kmh=50, wiggle=4.0, waves=2),
    ),
)

VILLAGE = MapSpec(
    "village",
    nodes=(
        Node("A", 0, 0, "bend", size=14),
        Node("B", 140, 0, "junction", main_axis="EW"),
        Node("C", 280, 0, "bend", size=14),
        Node("D", 0, 130, "bend", size=14),
        Node("E", 140, 130, "junction", main_axis="EW"),
        Node("F", 280, 130, "bend", size=14),
    ),
    roads=(
        Road("A", "B", 1, speed_kmh=30),
        Road("B", "C", 1, speed_kmh=30),
        Road("A", "D", 1, speed_kmh=30),
        Road("B", "E", 1, speed_kmh=30),
        Road("C", "F", 1, speed_kmh=30),
        Road("D", "E", 1, speed_kmh=30),
        Road("E", "F", 1, speed_kmh=30),
    ),
)

ROUNDABOUTS = MapSpec(
    "roundabouts",
    nodes=(
        Node("A", 0, 0, "bend", size=18),
        Node("B", 190, 0, "roundabout", radius=16),
        Node("C", 380, 0, "bend", size=18),
        Node("D", 0, 190, "junction", main_axis="NS", size=18),
        Node("E", 190, 190, "junction", main_axis="EW", size=20),
        Node("F", 380, 190, "roundabout", radius=16),
        Node("G", 0, 380, "junction", main_axis="NS", size=16),
        Node("H", 190, 380, "roundabout", radius=18),
        Node("I", 380, 380, "bend", size=18),
        Node("J", 190, 520, "bend", size=22),
        Node("M", 0, 520, "bend", size=22),
    ),
    roads=(
        Road("A", "B", 1, speed_kmh=40),
        Road("B", "C", 1, speed_kmh=40),
        Road("A", "D", 1, speed_kmh=40),
        Road("B", "E", 1, speed_kmh=40),
        Road("C", "F", 1, speed_kmh=40),
        Road("D", "E", 2, speed_kmh=50),
        Road("E", "F", 1, speed_kmh=40),
        Road("D", "G", 1, speed_kmh=40),
        Road("E", "H", 1, speed_kmh=40),
        Road("F", "I", 1, speed_kmh=40),
        Road("G", "H", 1, speed_kmh=40),
        Road("H", "I", 1, speed_kmh=40),
        Road("H", "J", 1, speed_kmh=40),
        Road("J", "M", 1, speed_kmh=40),
        Road("M", "G", 1, speed_kmh=40),
    ),
)

GRID = MapSpec(
    "grid",
    nodes=tuple(
        Node(
            f"{r}{c}", 160 * c, 160 * r,
            "bend" if (r in (0, 2) and c in (0, 2)) else "junction",
            main_axis="EW" if r == 1 else "NS",
            size=20 if (r in (0, 2) and c in (0, 2)) else 0.0,
        )
        for r in range(3)
        for c in range(3)
    )
    # The middle avenue widens to 3 lanes per direction around the central cross junction.
    + (Node("X1", 80, 160, "bend", size=20), Node("X2", 240, 160, "bend", size=20)),
    roads=tuple(
        [Road(f"{r}{c}", f"{r}{c + 1}", 2, speed_kmh=50) for r in (0, 2) for c in range(2)]
        + [Road("10", "X1", 2, speed_kmh=50), Road("X1", "11", 3, speed_kmh=50),
           Road("11", "X2", 3, speed_kmh=50), Road("X2", "12", 2, speed_kmh=50)]
        + [Road(f"{r}{c}", f"{r + 1}{c}", 2, speed_kmh=40 if c != 1 else 50) for r in range(2) for c in range(3)]
    ),
)

RURAL = MapSpec(
    "rural",
    nodes=(
        Node("A", 0, 0, "bend", size=20),
        Node("B", 280, 0, "junction", main_axis="EW"),
        Node("C", 560, 0, "bend", size=20),
        Node("D", 0, 260, "bend", size=20),
        Node("E", 280, 260, "junction", main_axis="EW"),
        Node("F", 560, 260, "bend", size=20),
    ),
    roads=(
        Road("A", "B", 1, width=3.0, speed_kmh=50, wiggle=6.0, waves=2),
        Road("B", "C", 1, width=3.0, speed_kmh=50, wiggle=5.0),
        Road("A", "D", 1, width=3.0, speed_kmh=40, wiggle=4.0),
        Road("B", "E", 1, width=3.0, speed_kmh=40, wiggle=5.0, waves=2),
        Road("C", "F", 1, width=3.0, speed_kmh=40, wiggle=4.0),
        Road("D", "E", 1, width=3.0, speed_kmh=50, wiggle=6.0, waves=2),
        Road("E", "F", 1, width=3.0, speed_kmh=50, wiggle=4.0),
    ),
)

BUILTIN_SPECS = (CENTRAL, VILLAGE, ROUNDABOUTS, GRID, RURAL)
for _spec in BUILTIN_SPECS:
    register_map(_spec)
