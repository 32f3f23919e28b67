"""Table 2 style report (Markdown, JSON, PNG plots) from per-route results.

Why this shape: the paper reports one survival-weighted number per method, town and
metric (Table 2) with no spread, so we print that table in the same layout (and the
paper's own numbers beside it), then a mean ± 95 % CI table over routes and seeds so a
reader can see whether differences are beyond noise.  Definitions live in
``semi_torchrl.evaluation.metrics``.

Every file is written atomically (``semi_torchrl.utils.io``: temporary file in the same
folder, fsync, ``os.replace``) so an interrupted evaluation never leaves a half-written report;
``append_route_result`` streams results as routes finish, one JSON line each.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semi_torchrl.evaluation.baselines import BASELINES
from semi_torchrl.evaluation.driving_score import INFRACTIONS, score_routes
from semi_torchrl.evaluation.leaderboard import global_records, outcomes_markdown
from semi_torchrl.evaluation.metrics import (
    DRIVING_METRICS,
    HIGHER_IS_BETTER,
    PAPER_METRICS,
    Aggregate,
    RouteResult,
    aggregate_all,
    check_metric,
)
from semi_torchrl.evaluation.paper_table2 import (  # noqa: F401  (re-exported)
    PAPER_METHOD_LABELS,
    PAPER_TABLE2,
    PAPER_TABLE2_COLUMNS,
    PAPER_TABLE2_TEXT,
)
from semi_torchrl.evaluation.route_records import route_records
from semi_torchrl.utils.io import atomic_write, atomic_write_with

LABELS = {
    "collision_rate": "Collision Rate(%)",
    "similarity": "Similarity(%)",
    "avg_speed_kmh": "Average Speed(km/h)",
    "timesteps": "Average Timesteps",
    "driving_score": "Driving Score",
    "route_completion": "Route Completion(%)",
    "success_rate": "Success Rate(%)",
    "distance_m": "Distance(m)",
}
FORMATS = {"collision_rate": "{:.2f}", "similarity": "{:.1f}", "avg_speed_kmh": "{:.1f}",
           "timesteps": "{:.0f}", "driving_score": "{:.1f}", "route_completion": "{:.1f}",
           "success_rate": "{:.1f}", "distance_m": "{:.0f}"}
INFRACTION_LABELS = {"vehicle_collision": "Vehicle collisions", "offroad": "Off-road",
                     "blocked": "Blocked (routes)", "min_speed": "Min speed (routes)"}
TOTAL = "Total"
MISSING = "—"

# ---------------------------------------------------------------- streamed results


def append_route_result(path_jsonl: str | os.PathLike, result: RouteResult) -> None:
    """Append one result as a JSON line and fsync, so finished routes survive a crash."""
    line = json.dumps(result.to_dict(), allow_nan=False) + "\n"
    path = Path(path_jsonl)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def load_results(path: str | os.PathLike) -> list[RouteResult]:
    """Read results from ``*.jsonl`` (streamed) or a report/list ``*.json``.

    A malformed *last* JSONL line (write cut by an interruption) is skipped with a
    warning; a malformed earlier line is corruption and raises.  When the same
    (town, route, seed, method) appears twice (a route re-run after resuming), the
    later entry wins.
    """
    path = Path(path)
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".jsonl":
        lines = [ln for ln in text.splitlines() if ln.strip()]
        rows = []
        for i, ln in enumerate(lines):
            try:
                rows.append(json.loads(ln))
            except json.JSONDecodeError as e:
                if i == len(lines) - 1:
                    warnings.warn(f"{path}: skipping truncated last line", stacklevel=2)
                    break
                raise ValueError(f"{path}:{i + 1}: malformed JSON line") from e
    else:
        data = json.loads(text)
        rows = data["routes"] if isinstance(data, dict) else data
    by_key: dict[tuple, RouteResult] = {}
    for row in rows:
        r = RouteResult.from_dict(row)
        by_key.pop(r.key, None)
        by_key[r.key] = r
    return list(by_key.values())


# ---------------------------------------------------------------- tables


def _natural_key(s: str) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def _display(metric: str, v: float | None) -> str:
    return MISSING if v is None or not math.isfinite(v) else FORMATS[metric].format(v)


def best_methods(values: Mapping[str, float | None], metric: str) -> set[str]:
    """Methods whose *displayed* value is best (ties as printed all win, as in the paper)."""
    check_metric(metric)
    shown = {m: float(_display(metric, v)) for m, v in values.items() if _display(metric, v) != MISSING}
    if not shown:
        return set()
    best = (max if HIGHER_IS_BETTER[metric] else min)(shown.values())
    return {m for m, v in shown.items() if v == best}


def render_table(
    values: Mapping[str, Mapping[str, Sequence[float | None]]],
    columns: Sequence[str],
    *,
    method_labels: Mapping[str, str] | None = None,
    fmt: Callable[[str, float | None], str] = _display,
) -> str:
    """Markdown table: rows metric × method, one column per town + Total, best in bold.

    ``values[metric][method]`` is a sequence aligned with ``columns``.
    """
    labels = method_labels or {}
    head = "| Metric | Method | " + " | ".join(columns) + " |"
    lines = [head, "|" + "---|" * (len(columns) + 2)]
    for metric, per_method in values.items():
        check_metric(metric)
        for vals in per_method.values():
            if len(vals) != len(columns):
                raise ValueError(f"{metric}: {len(vals)} values for {len(columns)} columns")
        bold = [best_methods({m: v[j] for m, v in per_method.items()}, metric)
                for j in range(len(columns))]
        for i, (method, vals) in enumerate(per_method.items()):
            cells = []
            for j, v in enumerate(vals):
                s = fmt(metric, v)
                cells.append(f"**{s}**" if method in bold[j] else s)
            name = f"**{LABELS[metric]}**" if i == 0 else ""
            lines.append(f"| {name} | {labels.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def paper_table2_markdown() -> str:
    """The paper's Table 2, bolded by the same rule as ours (matches the paper's bolding)."""
    printed = {
        (metric, v): text
        for metric, rows in PAPER_TABLE2_TEXT.items()
        for vals in rows.values()
        for text in vals
        for v in (float(text),)
    }
    return render_table(
        PAPER_TABLE2, PAPER_TABLE2_COLUMNS, method_labels=PAPER_METHOD_LABELS,
        fmt=lambda metric, v: printed[(metric, v)],
    )


def _layout(aggs: Mapping[str, Mapping[str, Aggregate]]):
    """Columns (towns + Total) and metrics: the paper's four, then ours where any test has one."""
    towns = sorted({t for per in aggs.values() for t in per if t != TOTAL}, key=_natural_key)
    ours = [m for m in DRIVING_METRICS if any(a.plain[m].n for per in aggs.values() for a in per.values())]
    return towns + [TOTAL], [*PAPER_METRICS, *ours]


def _driving_section(aggs: Mapping[str, Mapping[str, Aggregate]], metrics: Sequence[str],
                     referenced: bool) -> list[str]:
    """Totals of the paper's four metrics next to ours, the infraction counts, and why a
    column is missing (no expert reference, or an env without the keys)."""
    out = ["## Driving score (CARLA Leaderboard style) and infractions", "",
           "Driving score = route completion × 0.60 per vehicle collision × 0.65 per road "
           "departure × 0.70 for min speed (mean speed below half the surrounding traffic's); "
           "route completion = distance / the expert's distance on the same route and frame "
           "budget, capped at 100 %. All towns pooled, plain means (paper's four: as Table 2's "
           "Total); bold = best per column.", ""]
    totals = {meth: per[TOTAL] for meth, per in aggs.items()}
    if "distance_m" not in metrics:
        out += ["> Distance, route completion, driving score and infractions: **not available**: "
                "the environment emitted no `route_distance` (an env older than the town suite).", ""]
    elif not referenced or "route_completion" not in metrics:
        out += ["> Route completion and driving score: **not computed**: no expert results on "
                "these routes (evaluate the `expert` row on the same routes and frame budget).", ""]
    elif unref := sum(a.n_unreferenced for a in totals.values()):
        out += [f"> {unref} finished test(s) have no expert reference (the expert failed or did "
                "not run that route and frame budget): no completion or driving score for them.", ""]
    bold = {m: best_methods({meth: a.weighted[m] for meth, a in totals.items()}, m) for m in metrics}
    out += ["| Method | " + " | ".join(LABELS[m] for m in metrics) + " |",
            "|" + "---|" * (len(metrics) + 1)]
    for meth, a in totals.items():
        cells = [_display(m, a.weighted[m]) for m in metrics]
        cells = [f"**{c}**" if meth in bold[m] else c for m, c in zip(metrics, cells, strict=True)]
        out.append(f"| {meth} | " + " | ".join(cells) + " |")
    if "distance_m" in metrics:
        out += ["", "| Method | Tests | " + " | ".join(INFRACTION_LABELS.values())
                + " | No expert reference |", "|" + "---|" * (len(INFRACTIONS) + 3)]
        for meth, a in totals.items():
            counts = [MISSING if a.infractions.get(k) is None else str(a.infractions[k])
                      for k in INFRACTIONS]
            out.append(f"| {meth} | {a.n_tests - a.n_failed} | " + " | ".join(counts)
                       + f" | {a.n_unreferenced} |")
    return out + [""]


def _cell(aggs, method, col, fn):
    a = aggs[method].get(col)
    return None if a is None else fn(a)


def _ci_text(metric: str, s: Any) -> str:
    if s is None or s.n == 0:
        return MISSING
    hw = "n/a" if not math.isfinite(s.half_width) else FORMATS[metric].format(s.half_width)
    return f"{FORMATS[metric].format(s.mean)} ± {hw}"


def report_markdown(results: Sequence[RouteResult], *, title: str, notes: str = "",
                    reference: Sequence[RouteResult] | None = None) -> str:
    """Whole Markdown report: survival-weighted table, driving score and infractions,
    mean ± CI table, failures, paper.  ``reference``: the expert's results on the same
    routes (route completion's denominator; None: no completion or driving score)."""
    results = list(results)
    aggs = aggregate_all(results, reference=reference)
    columns, metrics = _layout(aggs)
    methods = list(aggs)
    weighted = {m: {meth: [_cell(aggs, meth, c, lambda a, m=m: a.weighted[m]) for c in columns]
                    for meth in methods} for m in metrics}
    out = [f"# {title}", ""]
    if notes:
        out += [notes, ""]
    # The untrained rows (expert, zero, stop) run once per route, with no training seed to
    # vary: they are compared on (town, route), the learned rows on (town, route, seed).
    routes = {meth: frozenset(r.key[:2] for r in results if r.method == meth) for meth in methods}
    seeded = {meth: frozenset(r.key[:3] for r in results if r.method == meth)
              for meth in methods if meth not in BASELINES}
    if len(set(routes.values())) > 1 or len(set(seeded.values())) > 1:
        out += ["> **Warning:** methods were run on different (town, route, seed) sets, so "
                "their columns are not directly comparable.", ""]
    out += [
        "## Table 2 (ours): survival-weighted, as paper §5.1", "",
        "Collision rate, similarity and speed: each test weighted by its surviving frames; "
        "average timesteps and ours (driving score, route completion, distance): plain mean "
        "over tests. Total pools all towns the same way. Bold = best per column: lowest "
        "collision rate, highest otherwise (highest speed is bolded as in the paper, though "
        "faster is not safer).", "",
        render_table(weighted, columns), "",
        *_driving_section(aggs, metrics, reference is not None),
        *outcomes_markdown(aggs, columns),
        "## Mean ± 95% CI over routes and seeds (Student-t; n/a when n = 1)", "",
        "| Metric | Method | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 2),
    ]
    for m in metrics:
        for i, meth in enumerate(methods):
            cells = [_ci_text(m, _cell(aggs, meth, c, lambda a, m=m: a.plain[m])) for c in columns]
            out.append(f"| {f'**{LABELS[m]}**' if i == 0 else ''} | {meth} | " + " | ".join(cells) + " |")
    for i, meth in enumerate(methods):
        cells = [_cell(aggs, meth, c, lambda a: f"{a.n_tests - a.n_failed}/{a.n_failed}") or MISSING
                 for c in columns]
        out.append(f"| {'**Tests (ok/failed)**' if i == 0 else ''} | {meth} | " + " | ".join(cells) + " |")
    failed = [r for r in results if r.failed]
    out += ["", "## Failed tests (excluded from all metrics)", ""]
    out += [f"- {r.method} {r.town} route {r.route} seed {r.seed}: {r.reason}" for r in failed] or ["None."]
    fallback = [f"{meth} {c}" for meth in methods for c, a in aggs[meth].items() if a.uniform_fallback]
    if fallback:
        out += ["", "Uniform weights (no surviving frames at all): " + ", ".join(fallback)]
    out += ["", "## Paper Table 2 (for reference; CARLA, not comparable in absolute terms)", "",
            paper_table2_markdown(), ""]
    return "\n".join(out)


# ---------------------------------------------------------------- plots


def plot_metric(aggs: Mapping[str, Mapping[str, Aggregate]], columns: Sequence[str],
                metric: str, path: str | os.PathLike) -> Path:
    """Grouped bars (plain mean, 95 % CI whiskers) per town, methods side by side;
    an ``x`` marks the survival-weighted Table 2 value."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # no global backend switch
    from matplotlib.figure import Figure

    check_metric(metric)
    methods = list(aggs)
    fig = Figure(figsize=(max(6.0, 1.4 * len(columns)), 4.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    x = np.arange(len(columns))
    width = 0.8 / max(len(methods), 1)
    for i, meth in enumerate(methods):
        pos = x - 0.4 + width * (i + 0.5)
        summ = [aggs[meth].get(c) for c in columns]
        mean = [a.plain[metric].mean if a else np.nan for a in summ]
        err = [a.plain[metric].half_width if a else np.nan for a in summ]
        err = [0.0 if not math.isfinite(e) else e for e in err]
        ax.bar(pos, mean, width, yerr=err, capsize=3, label=meth)
        ax.scatter(pos, [a.weighted[metric] if a else np.nan for a in summ], marker="x",
                   color="black", zorder=3, label="survival-weighted" if i == 0 else None)
    ax.set_xticks(x, list(columns))
    ax.set_ylabel(LABELS[metric])
    ax.set_title(f"{LABELS[metric]}: mean ± 95% CI over routes and seeds")
    ax.legend(fontsize="small")
    fig.tight_layout()
    # tight_layout leaves a placeholder layout engine, for which savefig draws the whole figure
    # once more before the real draw; that draw changes nothing here (the PNGs are byte for
    # byte the same) and was a quarter of each plot's time
    fig.set_layout_engine(None)
    return atomic_write_with(path, lambda f: fig.savefig(f, format="png", dpi=100))


# ---------------------------------------------------------------- entry point


def write_report(
    results: Sequence[RouteResult] | str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    title: str,
    notes: str = "",
    reference: Sequence[RouteResult] | None = None,
    policy_frequency: float | None = None,
    plots: bool = True,
) -> dict[str, Path]:
    """Write ``report.md``, ``results.json`` and (``plots``) ``<metric>.png`` into ``out_dir``.

    ``results`` is a list of RouteResult or a path accepted by ``load_results``;
    ``reference`` the expert's results on the same routes (``rollout.reference_results``),
    the denominator of route completion: without it, completion and driving score are null
    and the report says so.  ``results.json``'s ``aggregates[method][town or "Total"]``
    carries ``driving_score``, ``route_completion``, ``success_rate``, ``distance_m``,
    ``infractions``, ``infractions_per_km`` and ``driving_score_std``; ``records`` holds one
    CARLA-Leaderboard-style record per test (``route_records``) and ``global_records[method][town
    or "Total"]`` their Leaderboard global records (``leaderboard.global_record``);
    ``policy_frequency`` (env steps per second) gives the records their ``duration_game``.
    Returns ``{"markdown": ..., "json": ..., "plot_<metric>": ...}``. ``plots=False`` skips the
    PNGs: drawing them is nearly all of this function's time (0.75 s of matplotlib against
    0.01 s for the rest, for a 16-route report on the 2-core machine), and the Markdown and JSON
    hold the same numbers.
    """
    if isinstance(results, (str, os.PathLike)):
        results = load_results(results)
    results = list(results)
    if not results:
        raise ValueError("write_report needs at least one route result")
    out = Path(out_dir)
    reference = None if reference is None else list(reference)
    aggs = aggregate_all(results, reference=reference)
    columns, metrics = _layout(aggs)
    scored = score_routes(results, reference)
    records = route_records(scored, reference, policy_frequency=policy_frequency)
    payload = {
        "title": title,
        "notes": notes,
        "definitions": "see the module docstrings of semi_torchrl.evaluation.metrics, route_records and leaderboard",
        "columns": columns,
        "reference": None if reference is None else {
            "methods": sorted({r.method for r in reference}), "routes": len(reference)},
        "routes": [r.to_dict() for r in scored],
        "records": records,
        "global_records": global_records(records),
        "aggregates": {meth: {c: a.to_dict() for c, a in per.items()} for meth, per in aggs.items()},
        "paper_table2": {"columns": list(PAPER_TABLE2_COLUMNS), "values": PAPER_TABLE2},
    }
    md = report_markdown(results, title=title, notes=notes, reference=reference)
    paths = {
        "markdown": atomic_write(out / "report.md", md),
        "json": atomic_write_with(out / "results.json", binary=False,
                                  write=lambda f: json.dump(payload, f, indent=1, allow_nan=False)),
    }
    for m in metrics if plots else ():
        paths[f"plot_{m}"] = plot_metric(aggs, columns, m, out / f"{m}.png")
    return paths
