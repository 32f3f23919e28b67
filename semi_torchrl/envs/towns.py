"""The town suite: connected urban maps in one driving regime, with fixed seeded routes.

The paper collects demonstrations in one CARLA town (Town03, its richest) and evaluates on
towns with other layouts but the same urban regime, ten pre-set routes each, until 2500 frames
or a collision. Here a town is one of the maps of ``envs/maps.py`` (built from highway-env
blocks by ``envs/town_map.py``) plus a traffic count; a *route* is a reset seed: the seed fixes
the start, the chain of random destinations and the traffic. Evaluation seeds live in a
reserved range that collection refuses, so no demonstration is ever recorded on an evaluation
route.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from semi_torchrl.envs import maps as _maps  # noqa: F401  (registers the map specs)

EVAL_SEED_BASE = 1_000_000
"""Evaluation routes use seeds ``EVAL_SEED_BASE + i``; collection seeds must stay below it."""
MAX_EVAL_ROUTES = 10_000
PAPER_MAX_STEPS = 2500  # the paper's frame cap per test (§5.1)


@dataclass(frozen=True)
class Town:
    """One town of the suite.

    Attributes:
        name: registry key (also the map's name in ``envs/maps.py``).
        description: one line, what makes the town distinct.
        train: demonstrations are collected here.
        eval: it is part of the evaluation suite (the training town too, on its own routes).
        traffic: vehicles kept around the ego at density 1.
        max_steps: default episode cap in policy steps (the paper's 2500).
    """

    name: str
    description: str
    train: bool
    eval: bool
    traffic: int
    max_steps: int = PAPER_MAX_STEPS

    @property
    def map_name(self) -> str:
        return self.name


TOWNS: Mapping[str, Town] = MappingProxyType(
    {
        t.name: t
        for t in (
            Town("central", "The training town, with every block: bends, T and 4-way junctions, a "
                 "roundabout, 1-2 lane roads, a merge/diverge taper, a narrow rural loop.",
                 train=True, eval=True, traffic=12),
            Town("village", "Small and simple: one loop of single-lane 30 km/h roads, two T junctions.",
                 train=False, eval=True, traffic=8),
            Town("roundabouts", "Three roundabouts and two large junctions (one on a 2-lane road).",
                 train=False, eval=True, traffic=10),
            Town("grid", "A multi-lane grid (2 lanes per direction, 3 on the central avenue) of cross and T junctions.",
                 train=False, eval=True, traffic=14),
            Town("rural", "Long narrow (3 m) wiggling roads with two T junctions and little traffic.",
                 train=False, eval=True, traffic=3),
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
