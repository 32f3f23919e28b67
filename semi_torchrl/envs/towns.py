"""The scenario suite: "towns" built on highway-env scenarios, with fixed seeded routes.

The paper collects demonstrations in one CARLA town and evaluates on five (four unseen), ten
pre-computed routes each. Here a town is a highway-env scenario plus the ego's route goals,
traffic knobs and an episode cap; a *route* is a reset seed (the seed fixes the traffic and
draws the destination). Evaluation seeds live in a reserved range that collection refuses, so
no demonstration is ever recorded on an evaluation route.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

EVAL_SEED_BASE = 1_000_000
"""Evaluation routes use seeds ``EVAL_SEED_BASE + i``; collection seeds must stay below it."""
MAX_EVAL_ROUTES = 10_000


@dataclass(frozen=True)
class Town:
    """One scenario of the suite.

    Attributes:
        name: registry key.
        env_id: the highway-env scenario it is built on.
        description: one line, what makes the town distinct.
        train: demonstrations are collected here.
        eval: it is part of the evaluation suite.
        start: the route's start node (the ego spawns on a lane leaving it).
        destinations: route goal nodes; each episode draws one from its seed.
        laps: how many times a closed circuit is driven (racetrack), else 1.
        config: highway-env config overrides for this town.
        density_keys: config keys scaled by the ``density`` option (None: traffic is hard-coded
            by the scenario, so ``density < 1`` thins it by removing vehicles at reset).
        max_steps: default episode cap in policy steps.
        cruise_speed: the expert's desired speed on a straight, free road (m/s).
        multi_lane: the expert may change lanes (MOBIL) here.
    """

    name: str
    env_id: str
    description: str
    train: bool
    eval: bool
    start: str
    destinations: tuple[str, ...]
    laps: int = 1
    config: Mapping[str, Any] = field(default_factory=dict)
    density_keys: tuple[str, ...] = ()
    max_steps: int = 300
    cruise_speed: float = 10.0
    multi_lane: bool = False


TOWNS: Mapping[str, Town] = MappingProxyType(
    {
        t.name: t
        for t in (
            Town(
                name="roundabout",
                env_id="roundabout-v0",
                description="Two-lane roundabout with sine-curved access roads and entering/circulating "
                "traffic; the training town (curves + junction traffic, like the paper's Town03).",
                train=True,
                eval=True,
                start="ser",
                destinations=("exr", "nxr", "wxr", "sxr"),
            ),
            Town(
                name="highway",
                env_id="highway-fast-v0",
                description="Straight four-lane highway in dense, fast traffic (lane changes, cut-ins).",
                train=False,
                eval=True,
                start="0",
                destinations=("1",),
                config={"lanes_count": 4, "vehicles_count": 40, "vehicles_density": 1.5},
                density_keys=("vehicles_count", "vehicles_density"),
                cruise_speed=25.0,
                multi_lane=True,
            ),
            Town(
                name="intersection",
                env_id="intersection-v0",
                description="Four-way unsignalised intersection with crossing traffic; the ego turns "
                "left, right or goes straight and must yield to the priority road.",
                train=False,
                eval=True,
                start="o0",
                destinations=("o1", "o2", "o3"),
                config={"initial_vehicle_count": 10, "spawn_probability": 0.6},
                density_keys=("spawn_probability", "initial_vehicle_count"),
                cruise_speed=9.0,
            ),
            Town(
                name="racetrack",
                env_id="racetrack-v0",
                description="Narrow two-lane winding circuit with tight bends (one lap), a few slower vehicles.",
                train=False,
                eval=True,
                start="a",
                destinations=("a",),
                laps=1,
                config={"other_vehicles": 3},
                max_steps=500,
                density_keys=("other_vehicles",),
            ),
            Town(
                name="two_way",
                env_id="two-way-v0",
                description="Two-way rural road: slower vehicles ahead and oncoming traffic in the "
                "adjacent lane.",
                train=False,
                eval=True,
                start="a",
                destinations=("b",),
                cruise_speed=20.0,
            ),
        )
    }
)


def get_town(name: str) -> Town:
    """The town called ``name``; a clear error listing the valid names otherwise."""
    try:
        return TOWNS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown town {name!r}; valid towns: {sorted(TOWNS)}") from None


def train_towns() -> list[str]:
    return [n for n, t in TOWNS.items() if t.train]


def eval_towns() -> list[str]:
    return [n for n, t in TOWNS.items() if t.eval]


def eval_route_seeds(town: str, num_routes: int = 10) -> list[int]:
    """The fixed seeds of a town's evaluation routes (the same for every method)."""
    if not get_town(town).eval:
        raise ValueError(f"town {town!r} is not an evaluation town; eval towns: {eval_towns()}")
    if not 1 <= num_routes <= MAX_EVAL_ROUTES:
        raise ValueError(f"num_routes must be in [1, {MAX_EVAL_ROUTES}], got {num_routes}")
    return [EVAL_SEED_BASE + i for i in range(num_routes)]


def is_eval_seed(seed: int) -> bool:
    return EVAL_SEED_BASE <= int(seed) < EVAL_SEED_BASE + MAX_EVAL_ROUTES


def check_seed(seed: Any) -> int:
    """A valid reset seed: a non-negative int below 2**31."""
    if isinstance(seed, bool) or not isinstance(seed, int) and not hasattr(seed, "__index__"):
        raise ValueError(f"seed must be an int, got {seed!r}")
    seed = int(seed)
    if not 0 <= seed < 2**31:
        raise ValueError(f"seed must be in [0, 2**31), got {seed}")
    return seed


def check_collection_seed(seed: int) -> int:
    """Refuse evaluation seeds for demonstrations (the eval/collection split is enforced)."""
    seed = check_seed(seed)
    if is_eval_seed(seed):
        raise ValueError(
            f"seed {seed} is reserved for evaluation routes "
            f"[{EVAL_SEED_BASE}, {EVAL_SEED_BASE + MAX_EVAL_ROUTES}); collect with seeds below "
            f"{EVAL_SEED_BASE}"
        )
    return seed
