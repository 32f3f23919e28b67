"""rliable's aggregates (Agarwal et al. 2021) on Table 2's tests, with the crossed bootstrap.

The point statistics are rliable's own functions (``rliable.metrics``), run on a method's
observed tests; a "run" is a test ``(town, route, seed)`` and a task a town:

* **IQM** ``rliable.metrics.aggregate_iqm`` (``scipy.stats.trim_mean(x, 0.25)``: drop
  ``int(0.25 n)`` tests per end, mean of the rest), over every test of the method.
* **Probability of improvement** ``rliable.metrics.probability_of_improvement``: per town the
  Mann–Whitney U / (n m) of the two methods' tests (ties ½), averaged over the towns both
  have.  Called one town at a time because a town's tests may differ in number between the
  methods (failed tests drop out), which rliable's runs × tasks matrix cannot hold.  A lower
  collision rate is better: its scores go in negated.
* **Optimality gap** ``rliable.metrics.aggregate_optimality_gap``: γ − mean(min(score, γ)),
  reported for the driving score only, γ = 100 = the expert's score (``OPTIMALITY_GAP``).  The
  other metrics have no "good enough" threshold: collision rate is lower-is-better with its
  optimum 0 (the gap would be its mean), timesteps and speed have no target, and similarity
  measures imitation, not driving.  The driving score lies in [0, 100], so the gap is
  100 − the mean score; it is reported because it is rliable's robust-to-outliers summary.
* **Performance profile**: rliable's score distribution (``rliable.library.score_distributions``:
  the fraction of tests with score > τ), τ = 0, 1, …, 100 of the driving score, every row
  including the expert, zero and stop references; plotted by
  ``rliable.plot_utils.plot_performance_profiles``
  (:func:`semi_torchrl.evaluation.figures.save_performance_profiles`).  ``rliable.library``
  imports ``arch``, which fails under pandas 3: pyproject.toml pins ``pandas<3``.

The intervals are not rliable's: its stratified bootstrap resamples the runs of each task on
its own, while here seeds and routes are crossed and two methods are compared on the same
tests, so each statistic also has a weighted form for the crossed weights of
:mod:`~semi_torchrl.evaluation.crossed` (``*_stat``); at weights 1 it equals rliable's value
(tests/test_rliable.py checks that, and that a weight vector is the same as repeating tests).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from rliable import library as rll
from rliable import metrics as rly

from semi_torchrl.evaluation.crossed import Grid, Stat, _ratio, mean_stat

OPTIMALITY_GAP = {"driving_score": 100.0}  # γ per metric: the expert's driving score
PROFILE_METRIC = "driving_score"
PROFILE_TAUS = np.linspace(0.0, 100.0, 101)
PROFILE_MARKS = (0.0, 50.0, 90.0)  # the profile's points shown in the Markdown table

__all__ = ["OPTIMALITY_GAP", "PROFILE_TAUS", "aggregates_markdown", "iqm", "iqm_stat",
           "optimality_gap", "optimality_gap_stat", "performance_profile", "performance_profile_stat",
           "poi_stat", "probability_of_improvement"]


def _finite(values: Sequence[float] | np.ndarray) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64).ravel()
    return x[np.isfinite(x)]


def iqm(values: Sequence[float] | np.ndarray) -> float:
    """``rliable.metrics.aggregate_iqm`` of the finite values (NaN when there are none)."""
    x = _finite(values)
    return float(rly.aggregate_iqm(x)) if x.size else math.nan


def iqm_stat(v: np.ndarray) -> Stat:
    """IQM of the weighted multiset (integer weights = repeats), vectorised over resamples."""
    ok = np.flatnonzero(np.isfinite(v))
    xs = v[idx := ok[np.argsort(v[ok], kind="stable")]]

    def stat(w: np.ndarray) -> np.ndarray:
        hi = np.cumsum(c := w[:, idx], axis=1)
        n = hi[:, -1:] if hi.shape[1] else np.zeros((len(w), 1))
        k = np.floor(0.25 * n)
        keep = np.clip(np.minimum(hi, n - k) - np.maximum(hi - c, k), 0.0, None)
        return _ratio(keep @ xs, keep.sum(axis=1))

    return stat


def probability_of_improvement(x_by_task: Mapping[str, Sequence[float]],
                               y_by_task: Mapping[str, Sequence[float]],
                               higher_is_better: bool = True) -> float:
    """P(X better than Y): ``rliable.metrics.probability_of_improvement`` per task (town) on its
    finite scores, averaged over the tasks X and Y both have (NaN: none)."""
    sign = 1.0 if higher_is_better else -1.0
    ps = []
    for t in sorted(set(x_by_task) & set(y_by_task)):
        x, y = _finite(x_by_task[t]), _finite(y_by_task[t])
        if x.size and y.size:
            with warnings.catch_warnings():  # all-tied samples: U is fine, its p-value is not used
                warnings.simplefilter("ignore", RuntimeWarning)
                ps.append(float(rly.probability_of_improvement(sign * x[:, None], sign * y[:, None])))
    return float(np.mean(ps)) if ps else math.nan


def _beats(x: np.ndarray, y: np.ndarray, higher_is_better: bool) -> np.ndarray:
    better = x[:, None] > y[None, :] if higher_is_better else x[:, None] < y[None, :]
    return better + 0.5 * (x[:, None] == y[None, :])


def poi_stat(grid: Grid, vx: np.ndarray, vy: np.ndarray, higher_is_better: bool) -> Stat:
    """P(X better than Y) per town on the weighted tests (U of the weighted multisets),
    averaged over towns."""
    parts = []
    for t in range(len(grid.towns)):
        idx = np.flatnonzero(grid.town_of_cell() == t)
        mx, my = np.isfinite(x := vx[idx]), np.isfinite(y := vy[idx])
        m = np.where(mx[:, None] & my[None, :], _beats(np.nan_to_num(x), np.nan_to_num(y),
                                                        higher_is_better), 0.0)
        parts.append((idx, m, mx.astype(float), my.astype(float)))

    def stat(w: np.ndarray) -> np.ndarray:
        ps = [_ratio(((w[:, i] @ m) * w[:, i]).sum(axis=1), (w[:, i] @ mx) * (w[:, i] @ my))
              for i, m, mx, my in parts]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a resample with no valid town
            return np.nanmean(np.stack(ps), axis=0)

    return stat


def poi_by_town(grid: Grid, v: np.ndarray) -> dict[str, np.ndarray]:
    """``{town: its cells' values}``: the task layout of :func:`probability_of_improvement`."""
    town = grid.town_of_cell()
    return {t: v[town == i] for i, t in enumerate(grid.towns)}


def _gamma(metric: str) -> float:
    if metric not in OPTIMALITY_GAP:
        raise ValueError(f"no optimality-gap threshold for metric {metric!r}; "
                         f"defined for {sorted(OPTIMALITY_GAP)}")
    return OPTIMALITY_GAP[metric]


def optimality_gap(values: Sequence[float] | np.ndarray, metric: str = "driving_score") -> float:
    """``rliable.metrics.aggregate_optimality_gap`` of the finite values at γ = ``OPTIMALITY_GAP``."""
    x, gamma = _finite(values), _gamma(metric)
    return float(rly.aggregate_optimality_gap(x, gamma)) if x.size else math.nan


def optimality_gap_stat(v: np.ndarray, metric: str = "driving_score") -> Stat:
    """The weighted optimality gap: the weighted mean of γ − min(score, γ)."""
    gamma = _gamma(metric)
    return mean_stat(gamma - np.minimum(v, gamma))


def performance_profile(values: Sequence[float] | np.ndarray, taus: np.ndarray = PROFILE_TAUS) -> np.ndarray:
    """rliable's score distribution: the fraction of the finite values > τ, per τ."""
    x = _finite(values)
    return rll.score_distributions(x[:, None], np.asarray(taus)) if x.size else np.full(len(taus), math.nan)


def performance_profile_stat(v: np.ndarray, taus: np.ndarray = PROFILE_TAUS) -> Stat:
    """The weighted profile, ``[B, len(taus)]``: the weighted share of finite cells > τ."""
    above = np.where(np.isfinite(v)[:, None], v[:, None] > np.asarray(taus)[None, :], np.nan)
    return mean_stat(above)


def _cell(c: Mapping[str, Any] | None, fmt: str) -> str:
    if not c or c.get("value") is None:
        return "—"
    lo, hi = ("—" if c.get(k) is None else fmt.format(c[k]) for k in ("low", "high"))
    return f"{fmt.format(c['value'])} [{lo}, {hi}]"


def aggregates_markdown(groups: Sequence[tuple[str, Mapping[str, Any]]], conf: int) -> list[str]:
    """The Markdown of ``paired.summary``'s optimality gaps (one column per town group,
    ``groups`` the Total first) and of the Total's performance profile at ``PROFILE_MARKS``:
    one row per method, the reference rows included."""
    (total_name, total), rest = groups[0], groups[1:]
    gaps = {m: e for m, e in total.get("optimality_gap", {}).items() if e}
    if not gaps:
        return []
    metric = next(iter(next(iter(gaps.values()))))
    at = [int(np.argmin(np.abs(PROFILE_TAUS - t))) for t in PROFILE_MARKS]
    md = [f"### Optimality gap and performance profile of the {metric.replace('_', ' ')} "
          f"[{conf} % bootstrap CI]", "",
          f"rliable's definitions (`semi_torchrl.evaluation.aggregates` module docstring): optimality "
          f"gap = γ − mean over tests of min(score, γ), γ = {OPTIMALITY_GAP[metric]:.0f} (the expert's "
          f"score), lower is better; profile = share of the {total_name} tests with score > τ. "
          "Crossed seed × route bootstrap intervals.", "",
          "| Method | " + " | ".join(f"Optimality gap, {g}" for g, _ in groups) + " | "
          + " | ".join(f"{total_name}: score > {PROFILE_TAUS[j]:.0f}" for j in at) + " |",
          "|" + "---|" * (1 + len(groups) + len(at))]
    for m in gaps:
        cells = [_cell(sub.get("optimality_gap", {}).get(m, {}).get(metric), "{:.1f}")
                 for _, sub in [(total_name, total), *rest]]
        prof = total.get("performance_profile", {}).get(m, {}).get(metric)
        cells += [_cell({k: prof[k][j] for k in ("value", "low", "high")}, "{:.2f}") if prof else "—"
                  for j in at]
        md.append(f"| {m} | " + " | ".join(cells) + " |")
    return md + [""]
