"""Range checks of a config's numbers, from a table of intervals (``pipeline/ranges.py``).

Why a table and not a check per recipe: one entry per field name covers every schema that
holds the field (``eval.num_routes``, ``job.eval.num_routes``), and a test asserts that every
numeric field of every schema has one, so a new key cannot go unchecked.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from omegaconf import OmegaConf

from semi_torchrl.utils.errors import ConfigError

__all__ = ["check_ranges", "range_of"]


def _bounds(spec: str) -> tuple[float, float, bool, bool]:
    """``(lo, hi, lo_open, hi_open)`` of an interval written ``[1, inf)``, ``(0, 1]``, ..."""
    lo, hi = (x.strip() for x in spec[1:-1].split(","))
    return float(lo), float(hi), spec[0] == "(", spec[-1] == ")"


def _allowed(spec: str) -> str:
    lo, hi, lo_open, hi_open = _bounds(spec)
    if math.isinf(hi):
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"in {spec}"


def range_of(path: str, ranges: Mapping[str, str]) -> str | None:
    """The range of the longest dotted suffix of ``path`` in ``ranges`` (``job.eval.num_routes``
    -> ``eval.num_routes`` -> ``num_routes``), so one table serves every schema that nests it."""
    parts = path.split(".")
    for i in range(len(parts)):
        if (spec := ranges.get(".".join(parts[i:]))) is not None:
            return spec
    return None


def check_ranges(cfg: Any, ranges: Mapping[str, str], prefix: str = "") -> None:
    """ConfigError for the first number of ``cfg`` outside its range in ``ranges`` (field name
    or dotted suffix -> an interval like ``[1, inf)``; a list's or dict's numbers each).

    Why up front: a count of -1 otherwise fails only when its stage starts, maybe after an
    hour of training; None (an optional key left off) is always allowed."""
    if OmegaConf.is_config(cfg):  # plain values: a required key left '???' is not a number here
        try:
            cfg = OmegaConf.to_container(cfg, resolve=True)
        except Exception:  # noqa: BLE001  (an interpolation that cannot resolve yet: as written)
            cfg = OmegaConf.to_container(cfg, resolve=False)
    items = cfg.items() if isinstance(cfg, Mapping) else ()
    for key, value in items:
        path = f"{prefix}{key}"
        spec = range_of(path, ranges)
        if isinstance(value, dict):
            if spec is None:
                check_ranges(value, ranges, f"{path}.")
                continue
            values = [(f"{path}.{k}", v) for k, v in value.items()]
        elif isinstance(value, list):
            values = [(f"{path}[{i}]", v) for i, v in enumerate(value)]
        else:
            values = [(path, value)]
        if spec is None:
            continue
        lo, hi, lo_open, hi_open = _bounds(spec)
        for where, v in values:
            if v is None or isinstance(v, bool) or not isinstance(v, int | float):
                continue
            if (v < lo or (lo_open and v == lo) or v > hi or (hi_open and v == hi)) or math.isnan(v):
                raise ConfigError(f"{where}={v!r} is out of range: allowed {_allowed(spec)}")
