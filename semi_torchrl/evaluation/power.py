"""The power of Table 2's design: what SEMI − SW difference the tests can detect, and the
seeds × routes a given effect needs.

A two-sided normal-approximation test of the mean paired difference, its variance from crossed
random effects ``d = town mean + route(town) + seed + residual`` (ANOVA method of moments on the
complete routes × seeds table): ``Var(mean) = σ_route²/R + σ_seed²/S + σ_res²/(R S)``;
σ_seed² / total is the intra-seed correlation, Var / iid variance the design effect.  With 3
seeds σ_seed² has 2 df (relative SE √(2/df) = 100 %), so the sizes are rough and reported with
their df and with σ_seed² = 0 as the other end.  The Total's MDE uses the crossed-bootstrap SE
of SEMI − SW (:mod:`~semi_torchrl.evaluation.crossed`), scaled to other designs by the same
model (an assumption).  Normal quantiles: ``scipy.stats.norm`` (``stats.normal_z``).  The seed-level t-test's own
power is :func:`semi_torchrl.evaluation.stats.paired_t_power`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from semi_torchrl.evaluation.crossed import Grid, _column
from semi_torchrl.evaluation.stats import normal_z

PAPER_EFFECT = -0.45  # the paper's SEMI vs SW Total collision rate: 0.33 vs 0.59
SEED_OPTIONS = (3, 5, 10, 20)


@dataclass
class VarianceComponents:
    """Crossed random effects of a paired difference (module docstring); variances ≥ 0."""

    mean: float
    route: float
    seed: float
    residual: float
    df_route: int
    df_seed: int
    df_residual: int
    n_routes: int  # all towns together
    n_seeds: int
    n_towns: int

    def variance_of_mean(self, n_routes: int | None = None, n_seeds: int | None = None) -> float:
        r, s = n_routes or self.n_routes, n_seeds or self.n_seeds
        return self.route / r + self.seed / s + self.residual / (r * s)

    def design_effect(self) -> float:
        iid = (self.route + self.seed + self.residual) / (self.n_routes * self.n_seeds)
        return self.variance_of_mean() / iid if iid > 0 else math.nan

    def to_dict(self) -> dict[str, Any]:
        total = (self.route + self.seed + self.residual) or math.nan
        return dict(vars(self)) | {"icc_seed": self.seed / total, "icc_route": self.route / total,
                                   "design_effect": self.design_effect(),
                                   "se_mean": math.sqrt(self.variance_of_mean())}


def variance_components(grid: Grid, d: np.ndarray) -> VarianceComponents:
    """ANOVA estimates on the routes whose every seed has a finite difference ``d`` (cells)."""
    s = len(grid.seeds)
    table = d.reshape(-1, s)
    town = np.repeat(np.arange(len(grid.towns)), [len(rs) for rs in grid.routes])
    keep = np.isfinite(table).all(axis=1)
    table, town = table[keep], town[keep]
    r, t = table.shape[0], len(np.unique(town))
    if s < 2 or r - t < 1:
        raise ValueError(f"variance components need >= 2 seeds and more routes than towns "
                         f"(complete routes {r}, towns {t}, seeds {s})")
    m_r, m_s, g = table.mean(axis=1), table.mean(axis=0), table.mean()
    town_mean = np.array([m_r[town == i].mean() for i in town])
    ms_route = s * float(((m_r - town_mean) ** 2).sum()) / (r - t)
    ms_seed = r * float(((m_s - g) ** 2).sum()) / (s - 1)
    ms_res = float(((table - m_r[:, None] - m_s[None, :] + g) ** 2).sum()) / ((r - 1) * (s - 1))
    return VarianceComponents(
        mean=float(g), route=max(0.0, (ms_route - ms_res) / s), seed=max(0.0, (ms_seed - ms_res) / r),
        residual=ms_res, df_route=r - t, df_seed=s - 1, df_residual=(r - 1) * (s - 1),
        n_routes=r, n_seeds=s, n_towns=t)



def minimum_detectable_effect(vc: VarianceComponents, n_routes: int | None = None,
                              n_seeds: int | None = None, alpha: float = 0.05,
                              power: float = 0.8) -> float:
    """|effect| a two-sided level-α z-test detects with ``power``: (z_{1−α/2} + z_power)·SE."""
    return normal_z(alpha, power) * math.sqrt(vc.variance_of_mean(n_routes, n_seeds))


def _routes_per_town(vc: VarianceComponents, budget_var: float, s: int) -> int | None:
    """Fewest routes per town with Var(mean) ≤ budget_var at ``s`` seeds (None: unreachable)."""
    left, per_route = budget_var - vc.seed / s, vc.route + vc.residual / s
    if left <= 0:
        return None
    return max(1, math.ceil(per_route / left / vc.n_towns - 1e-9)) if per_route > 0 else 1


def required_seeds_routes(vc: VarianceComponents, effect: float, *, scale: float = 1.0,
                          seeds: Sequence[int] = SEED_OPTIONS, alpha: float = 0.05,
                          power: float = 0.8, max_seeds: int = 1000) -> dict[str, Any]:
    """Designs whose MDE (SE × ``scale``) reaches |effect|, at the same number of towns:
    ``by_seeds`` the fewest routes per town for each seed count in ``seeds`` (None:
    unreachable, σ_seed²/S alone exceeds the budget), ``cheapest`` the seed count ≤
    ``max_seeds`` needing the fewest tests, ``min_seeds`` the fewest seeds that can reach it
    at all (with unlimited routes)."""
    budget = (abs(effect) / (normal_z(alpha, power) * scale)) ** 2

    def row(s: int) -> dict[str, Any]:
        rt = _routes_per_town(vc, budget, s)
        return {"seeds": s, "routes_per_town": rt,
                "tests": None if rt is None else rt * vc.n_towns * s}

    ok = [r for s in range(2, max_seeds + 1) if (r := row(s))["tests"] is not None]
    return {"by_seeds": [row(int(s)) for s in seeds],
            "cheapest": min(ok, key=lambda r: r["tests"]) if ok else None,
            "min_seeds": ok[0]["seeds"] if ok else None}


def design_power(g: Grid, ba: dict, bb: dict, total_diff: dict, *, effect: float, alpha: float,
                 power: float) -> dict[str, Any]:
    """MDE of this run and the design the paper's relative effect needs (module docstring)."""
    out: dict[str, Any] = {"alpha": alpha, "power": power, "effect_relative": effect,
                           "test": "two-sided z-test of the mean paired difference, variance "
                                   "from crossed route(town) + seed + residual components"}
    kw, vcs = {"alpha": alpha, "power": power}, {}
    for metric in ("collision_rate", "driving_score"):
        vb = _column(bb, g, metric)
        try:
            vcs[metric] = vc = variance_components(g, _column(ba, g, metric) - vb)
        except ValueError as e:
            out[metric] = {"error": str(e)}
            continue
        mde, ref = minimum_detectable_effect(vc, **kw), float(np.nanmean(vb))
        out[metric] = {"components": vc.to_dict(), "mde": mde, "reference_mean": ref,
                       "mde_relative": mde / ref if ref else math.nan}
    if (vc := vcs.get("collision_rate")) is None:
        return out
    c, ref_total, se_total = out["collision_rate"], total_diff["reference_total"], total_diff["se"]
    target, se0 = effect * c["reference_mean"], math.sqrt(vc.variance_of_mean())
    req = {"per_test": required_seeds_routes(vc, target, **kw), "per_test_no_seed_component":
           required_seeds_routes(dataclasses.replace(vc, seed=0.0), target, **kw)}
    if se0 > 0 and math.isfinite(se_total):
        req["total"] = required_seeds_routes(vc, effect * ref_total, scale=se_total / se0, **kw)
    c |= {"target": target, "required": req}
    mde_total = normal_z(alpha, power) * se_total
    out["total_collision_rate"] = {
        "se_bootstrap": se_total, "mde": mde_total, "reference_total": ref_total,
        "target": effect * ref_total, "mde_relative": mde_total / ref_total if ref_total else math.nan}
    return out
