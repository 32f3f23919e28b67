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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from semi_torchrl.envs import maps as _maps
from semi_torchrl.envs.town_map import MapSpec, build_map, map_spec, register_map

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
        """The map's name in the map registry (the town's own name)."""
        return self.name


_TOWNS: dict[str, Town] = {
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
_BUILTIN = frozenset(_TOWNS)
assert _BUILTIN == {s.name for s in _maps.BUILTIN_SPECS}, "every built-in town has a map in envs/maps.py"

TOWNS: Mapping[str, Town] = MappingProxyType(_TOWNS)
"""Every registered town by name: the five built-in ones, then those of :func:`register_town`
(a read-only view: it shows later registrations too)."""


def register_town(spec: MapSpec, traffic: int, *, description: str = "", train: bool = False,
                  eval: bool = True, max_steps: int = PAPER_MAX_STEPS) -> Town:
    """Add a town built from ``spec`` (a :class:`~semi_torchrl.envs.MapSpec`) to :data:`TOWNS`.

    Why a function and not an entry in ``envs/maps.py``: users add towns from their own module,
    and everything downstream (``make_env``, collection, ``evaluate_policy``, the main job's and
    table2's ``eval.towns``) looks towns up by name here. The map is built once now, so a bad
    spec fails at registration, naming the node or road. Worker processes (evaluation pools,
    collectors, Ray tasks) get the user's towns shipped with their work (:func:`user_towns`),
    so a town registered in the driver also exists there.

    ``traffic``: vehicles kept around the ego; ``train``: demonstrations may be collected here;
    ``eval``: part of the evaluation suite (``eval_towns()``). Registering the same town twice
    is a no-op; another town under a taken name is an error.
    """
    if not isinstance(spec, MapSpec):
        raise TypeError(f"spec must be a semi_torchrl.envs.MapSpec, got {type(spec).__name__}")
    if isinstance(traffic, bool) or not isinstance(traffic, int) or traffic < 0:
        raise ValueError(f"traffic must be an int >= 0 (vehicles around the ego), got {traffic!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
    town = Town(spec.name, description or f"user town {spec.name!r}", train=bool(train),
                eval=bool(eval), traffic=traffic, max_steps=max_steps)
    known = _TOWNS.get(spec.name)
    if known is not None:
        if known == town and map_spec(spec.name) == spec:
            return known
        raise ValueError(f"town {spec.name!r} is already registered with another map or settings; "
                         f"choose another name (taken: {sorted(_TOWNS)})")
    build_map(spec)  # a bad spec fails here, not in the first env
    register_map(spec)
    _TOWNS[town.name] = town
    return town


def user_towns() -> tuple[tuple[MapSpec, Town], ...]:
    """The towns registered beyond the built-in ones, as ``(spec, town)``: what a worker
    process needs to know them (:func:`restore_towns`)."""
    return tuple((map_spec(n), t) for n, t in _TOWNS.items() if n not in _BUILTIN)


def restore_towns(entries: Sequence[tuple[MapSpec, Town]]) -> None:
    """Register ``entries`` of :func:`user_towns` here (in a worker; idempotent)."""
    for spec, t in entries:
        register_town(spec, t.traffic, description=t.description, train=t.train, eval=t.eval,
                      max_steps=t.max_steps)


class WithTowns:
    """``fn`` that first registers the driver's user towns in the process it runs in.

    Why: collectors and Ray actors pickle an env factory and call it in a fresh process, which
    knows only the built-in towns; wrapping the factory carries the user's towns with it.
    """

    def __init__(self, fn: Callable[..., Any], towns: Sequence[tuple[MapSpec, Town]] | None = None):
        self.fn = fn
        self.towns = tuple(user_towns() if towns is None else towns)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        restore_towns(self.towns)
        return self.fn(*args, **kwargs)


def get_town(name: str) -> Town:
    """The town called ``name``; a clear error listing the valid names otherwise."""
    try:
        return TOWNS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown town {name!r}; valid towns: {sorted(TOWNS)}") from None


def train_towns() -> list[str]:
    """The towns demonstrations may be collected in."""
    return [n for n, t in TOWNS.items() if t.train]


def eval_towns() -> list[str]:
    """The evaluation suite's towns, the training town included (on its own routes)."""
    return [n for n, t in TOWNS.items() if t.eval]


def eval_route_seeds(town: str, num_routes: int = 10) -> list[int]:
    """The fixed seeds of a town's evaluation routes (the same for every method)."""
    if not get_town(town).eval:
        raise ValueError(f"town {town!r} is not an evaluation town; eval towns: {eval_towns()}")
    if not 1 <= num_routes <= MAX_EVAL_ROUTES:
        raise ValueError(f"num_routes must be in [1, {MAX_EVAL_ROUTES}], got {num_routes}")
    return [EVAL_SEED_BASE + i for i in range(num_routes)]


def is_eval_seed(seed: int) -> bool:
    """Whether ``seed`` is in the range reserved for evaluation routes."""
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
