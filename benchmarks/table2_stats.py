"""Paired statistics of a Table 2 run: SEMI − every other registered method on the same tests.

Reads a ``benchmarks/table2.py`` run directory (``<out_dir>/<preset>``: one folder per suite
with ``<method>_s<seed>/eval/routes.jsonl`` and ``baselines.jsonl``) and writes
``<results>/table2_<preset>_stats.json`` and ``.md``: per suite, the paired bootstrap
differences beside the seed-level t-test (a claim needs both: the interval excludes 0 and
p < 0.05), the Table 2 Totals with intervals, IQM and probability of improvement, each for
every town, the training town and the unseen towns apart, and the power of the design
(definitions: ``semi_torchrl.evaluation.paired`` and ``seed_level``).  With both suites, a
``confusion`` block: SW's confounded loss and every row's recovery fraction of it, with the
seeds a seed-level test needs (``seed_level.confusion``).  The JSON also
carries every suite's per-route rows, so the statistics can be recomputed from the committed
file alone (``root=`` that JSON).  ``table2.py`` calls ``write_stats`` after each run.  A
suite with SEMI ablation rows (run folders ``<row>_s<seed>`` of SEMI runs) also gets
``table2_<preset>_ablations.*``: each row paired with ``semi`` on the same tests.  Each stats
file has a forest plot of its paired differences beside it (``*_paired.png``) and the
performance profiles of the driving score, every row with the expert, zero and stop references
(``*_profile.png``, rliable's plot; the optimality gap, γ = 100, is in the tables).

``root`` may name several sources, comma-separated (run directories and stats JSONs): their
rows are merged by test (town, route, seed, row), so rows run later can be paired
with committed ones.  A test that two sources both hold must carry the same metrics, or the
merge stops naming the test and the fields that differ: a re-run that did not reproduce the
committed rows is refused, not silently mixed in.

    python benchmarks/table2_stats.py root=runs/table2/reduced
    python benchmarks/table2_stats.py root=benchmarks/results/table2_reduced_stats.json  # recompute
    python benchmarks/table2_stats.py root=benchmarks/results/table2_reduced_dagger_stats.json,runs/t2/reduced_dagger
    python benchmarks/table2_stats.py "root=benchmarks/results/confusion/table2_confusion_*_stats.json" preset=confusion
    python benchmarks/table2_stats.py "root=benchmarks/results/confusion_10hz/*_stats.json" preset=confusion_10hz rows=sw,cnn
    keys: root (required; one source or several, comma-separated, each a path or a glob pattern), results (benchmarks/results),
          preset (the first source's name, or its JSON's), resamples (10000), seed (0),
          rows (null: every row; else comma-separated rows to keep, with the reference rows)
"""

from __future__ import annotations

import dataclasses
import glob
import json
import math
import os
import platform
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semi_torchrl.evaluation.aggregates import aggregates_markdown
from semi_torchrl.evaluation.figures import save_performance_profiles
from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.evaluation.paired import HEADLINE_METRICS, N_RESAMPLES, PAIRED_METRICS
from semi_torchrl.evaluation.report import FORMATS, LABELS, MISSING, load_results
from semi_torchrl.evaluation.rollout import BASELINES
from semi_torchrl.evaluation.seed_level import (
    TOTAL,
    confusion,
    confusion_markdown,
    row_losses,
    row_losses_markdown,
    suite_summary,
)
from semi_torchrl.methods import METHODS
from semi_torchrl.utils.config import key_values
from semi_torchrl.utils.io import atomic_write, atomic_write_with, write_json_atomic
from semi_torchrl.utils.results import machine

RESULTS = Path(__file__).resolve().parent / "results"
LOSS_ENDINGS = ("blocked", "vehicle_collision")  # per-test 0/1 fields of RouteResult


def load_run(root: str | os.PathLike) -> dict[str, list[RouteResult]]:
    """``{suite: results}`` of a run directory (every row's routes and the baselines).

    A run folder is ``<row>_s<seed>``; an ablation row's run is a SEMI run, so its routes are
    relabelled with the row name (as ``table2.py`` does)."""
    root = Path(root)
    suites = {}
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        rows = []
        for f in sorted(d.glob("*/eval/routes.jsonl")):
            row = f.parent.parent.name.rpartition("_s")[0]
            rows += [r if r.method == row else dataclasses.replace(r, method=row) for r in load_results(f)]
        rows += [r for f in sorted(d.glob("baselines.jsonl")) for r in load_results(f)]
        if rows:
            suites[d.name] = rows
    if not suites:
        raise ValueError(f"{root}: no suite folder with */eval/routes.jsonl or baselines.jsonl")
    return suites


def split_ablations(suites: Mapping[str, Sequence[RouteResult]]) -> tuple[dict, dict, list[str]]:
    """(the method and baseline rows, {suite: those + the ablation rows} where a suite has
    ablation rows, the ablation row names)."""
    known = set(METHODS) | set(BASELINES)
    main_rows = {s: [r for r in rs if r.method in known] for s, rs in suites.items()}
    names = list(dict.fromkeys(r.method for rs in suites.values() for r in rs if r.method not in known))
    ablated = {s: list(rs) for s, rs in suites.items() if any(r.method not in known for r in rs)}
    return main_rows, ablated, names


def load_stats(path: str | os.PathLike) -> tuple[dict[str, list[RouteResult]], dict[str, Any]]:
    """The per-route rows and the meta of a stats JSON written by ``write_stats``."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    return ({s: [RouteResult.from_dict(row) for row in v["routes"]] for s, v in data["suites"].items()},
            data.get("meta", {}))


# set against the suite's expert rows when the statistics are computed, so not compared
_DERIVED = ("route_completion", "driving_score")


def merge_sources(sources: Sequence[Mapping[str, Sequence[RouteResult]]]) -> dict[str, list[RouteResult]]:
    """``{suite: rows}`` of several sources, each test once.

    A test held by two sources is kept once if its metrics agree (the derived scores aside);
    otherwise a ``ValueError`` names the test and the differing fields.  Why strict: the point
    of merging is to pair new rows with committed ones of the *same* runs, and a re-run that
    did not reproduce them would quietly change the committed rows' meaning."""
    merged: dict[str, dict[tuple, RouteResult]] = {}
    for i, source in enumerate(sources):
        for suite, rows in source.items():
            seen = merged.setdefault(suite, {})
            for r in rows:
                old = seen.setdefault(r.key, r)
                if old is r:
                    continue
                a, b = ({k: json.dumps(v) for k, v in x.to_dict().items() if k not in _DERIVED}
                        for x in (old, r))
                if diff := sorted(k for k in a if a[k] != b[k]):
                    raise ValueError(f"source {i + 1}: test {suite}/{r.key} is already held by an earlier "
                                     f"source with other metrics ({', '.join(diff)}); a merged test must "
                                     "be the same run in both")
    return {s: list(v.values()) for s, v in merged.items()}


def _ci(metric: str, c: Mapping[str, Any] | None, fmt: str | None = None) -> str:
    if not c or c.get("value") is None:
        return MISSING
    f = fmt or FORMATS[metric]
    lo, hi = (MISSING if c.get(x) is None else f.format(c[x]) for x in ("low", "high"))
    return f"{f.format(c['value'])} [{lo}, {hi}]"


def _n(v: Any) -> str:
    return "unreachable" if v is None else str(v)


def _power_md(p: Mapping[str, Any] | None, base: str) -> list[str]:
    c = (p or {}).get("collision_rate") or {}
    if "components" not in c:
        return ["### Power", "", f"Not computed: {c.get('error', 'no SW rows paired with ' + base)}.", ""]
    vc, tot, req = c["components"], p.get("total_collision_rate", {}), c["required"]
    md = [f"### Power ({round(100 * p['power'])} % power, two-sided α = {p['alpha']})", "",
          f"Method: {p['test']}. Per-test paired {base} − sw collision rate: mean {vc['mean']:.3f} pp, analytic SE "
          f"{vc['se_mean']:.3f} ({vc['n_routes']} routes × {vc['n_seeds']} seeds). Variance "
          f"components: route {vc['route']:.3f} (df {vc['df_route']}), seed {vc['seed']:.3f} "
          f"(df {vc['df_seed']}), residual {vc['residual']:.3f} (df {vc['df_residual']}); "
          f"intra-seed correlation {vc['icc_seed']:.2f}, intra-route {vc['icc_route']:.2f}, "
          f"design effect {vc['design_effect']:.2f}.", "",
          f"- Minimum detectable effect of this run, per-test mean: **{c['mde']:.3f} pp** "
          f"({100 * c['mde_relative']:.0f} % of sw's mean per-test collision rate, {c['reference_mean']:.3f} %)."]
    if tot:
        md.append(f"- Minimum detectable effect of the Total (bootstrap SE {tot['se_bootstrap']:.3f}): "
                  f"**{tot['mde']:.3f} pp** ({100 * tot['mde_relative']:.0f} % of sw's Total, "
                  f"{tot['reference_total']:.3f} %).")
    if (d := p.get("driving_score") or {}).get("mde") is not None:
        md.append(f"- Driving score: minimum detectable effect {d['mde']:.1f} points "
                  f"({100 * d['mde_relative']:.0f} % of sw's mean {d['reference_mean']:.1f}).")
    rows = {"per-test mean": req["per_test"], "per-test, σ_seed² = 0": req["per_test_no_seed_component"]}
    if "total" in req:
        rows["Total (SE scaled)"] = req["total"]
    seeds = [x["seeds"] for x in req["per_test"]["by_seeds"]]
    md += ["", f"Routes per town needed to detect the paper's {round(100 * p['effect_relative'])} % "
           f"(relative to sw: {c['target']:.3f} pp per-test, {tot.get('target', math.nan):.3f} pp "
           f"on the Total), at {vc['n_towns']} towns:", "",
           "| Estimate | " + " | ".join(f"{s} seeds" for s in seeds)
           + " | fewest seeds | cheapest (seeds × routes/town = tests) |",
           "|" + "---|" * (len(seeds) + 3)]
    for name, r in rows.items():
        ch = r["cheapest"]
        md.append(f"| {name} | " + " | ".join(_n(x["routes_per_town"]) for x in r["by_seeds"])
                  + f" | {_n(r['min_seeds'])} | " + ("unreachable" if ch is None else
                  f"{ch['seeds']} × {ch['routes_per_town']} = {ch['tests']}") + " |")
    md += ["", f"Caveat: the seed component rests on {vc['df_seed']} df (relative SE of a variance "
           f"≈ √(2/df) = {math.sqrt(2 / max(vc['df_seed'], 1)):.0%}) and a z-test with few seeds is "
           "optimistic; the σ_seed² = 0 row is the other end. The components were measured on this "
           "run's routes, frame cap and training budget; a preset that changes those changes them. "
           "Read the sizes as orders of magnitude.", ""]
    return md


def _groups(s: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """(town group, its statistics): the Total (``s`` itself), then the towns apart."""
    towns = s.get("towns") or {}
    return [(TOTAL, s)] + [(g, towns[g]) for g in towns.get("groups", {}) if g != TOTAL and g in towns]


def _seed(k: str, e: Mapping[str, Any]) -> str:
    t = e.get("seed_level") or {}
    if t.get("p") is None:
        return f"{MISSING} | {MISSING}"
    f = FORMATS[k]
    lo, hi = (MISSING if t.get(x) is None else f.format(t[x]) for x in ("low", "high"))
    return f"{f.format(t['mean'])} [{lo}, {hi}] | {t['t']:.2f} ({t['df']}), p = {t['p']:.3f}"


def _paired_row(other: str, k: str, g: str, e: Mapping[str, Any]) -> str:
    said = e.get("claim", "no claim")
    diff, said = (f"**{_ci(k, e['mean_difference'])}**", f"**{said}**") if said != "no claim" \
        else (_ci(k, e["mean_difference"]), said)
    return (f"| {other} | {LABELS[k]} | {g} | {diff} | {_seed(k, e)} | {_ci(k, e['total_difference'])} | "
            f"{_ci(k, e['probability_of_improvement'], '{:.2f}')} | {e['n_pairs']} ({e['n_dropped']}) | {said} |")


def summary_markdown(s: Mapping[str, Any], *, title: str, power: bool = True) -> str:
    """A Markdown section of ``seed_level.suite_summary``'s dict: paired differences with the
    seed test, Totals, IQM, optimality gap and performance profile (Total, training town,
    unseen towns), power."""
    st, base = s["settings"], s["settings"]["baseline"]
    conf, groups = round(100 * st["confidence"]), _groups(s)
    md = [f"## {title}", "", f"Bootstrap: {st['n_resamples']} resamples (seed {st['seed']}), "
          f"{st['bootstrap']}; paired by (town, route, seed); {conf} % percentile intervals. "
          f"IQM, probability of improvement, optimality gap, performance profile: {st['aggregates']}. Definitions: "
          f"`{s['definitions']}`.", "",
          "Towns: " + "; ".join(f"{g} = {', '.join((s.get('towns') or {}).get('groups', {}).get(g, []))}"
                                for g, _ in groups[1:]) + "." if len(groups) > 1 else
          "Towns: the Total only (no training town beside unseen ones).", ""]
    if s["paired"]:
        md += [f"### Paired differences {base} − compared row", "",
               f"Mean paired diff: mean over tests of ({base} − row), two-level bootstrap; seed-level: "
               f"the mean of the per-seed mean differences with its t interval, and the paired t-test "
               f"over seeds (t, df = seeds − 1, two-sided p); Total diff: difference of the Table 2 "
               f"Totals; P({base} better): probability of improvement (a lower collision rate is "
               f"better). A claim (bold) needs the bootstrap interval to exclude 0 and p < 0.05.", "",
               f"| Compared row | Metric | Towns | Mean paired diff [{conf} % CI] | Seed-level mean "
               f"[{conf} % t CI] | t (df), p | Total diff | P({base} better) | Pairs (dropped) | Claim |",
               "|---|---|---|---|---|---|---|---|---|---|"]
        md += [_paired_row(other, k, g, e) for other in s["paired"] for k in s["paired"][other]
               for g, sub in groups if (e := sub["paired"].get(other, {}).get(k))]
        md.append("")
    for name, metrics, key in (("Table 2 Totals", HEADLINE_METRICS, "headline"),
                               ("IQM over tests", PAIRED_METRICS, "iqm")):
        md += [f"### {name} [{conf} % bootstrap CI]", "",
               "| Method | Towns | " + " | ".join(LABELS[k] for k in metrics) + " |",
               "|" + "---|" * (len(metrics) + 2)]
        md += [f"| {m} | {g} | " + " | ".join(_ci(k, sub[key][m].get(k)) for k in metrics) + " |"
               for m in s[key] for g, sub in groups if m in sub[key]]
        md.append("")
    md += aggregates_markdown(groups, conf)
    md += [f"Skipped: {x}" for x in s["skipped"]] + ([""] if s["skipped"] else [])
    return "\n".join(md + (_power_md(s.get("power"), base) if power else []))


def plot_paired(stats: Mapping[str, Any], path: str | os.PathLike, *, title: str) -> Path | None:
    """A forest plot: per suite and paired metric, each compared row's mean paired difference
    (SEMI − row) with its bootstrap interval; 0 (no difference) is drawn. None without pairs."""
    rows = [(suite, m) for suite, v in stats.items() for m in PAIRED_METRICS
            if any(m in e for e in v["paired"].values())]
    if not rows:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(rows), figsize=(3.6 * len(rows), 0.5 + 0.45 * max(
        len(v["paired"]) for v in stats.values()) + 1.2), squeeze=False)
    for ax, (suite, m) in zip(axes[0], rows, strict=True):
        base = stats[suite]["settings"]["baseline"]
        items = [(o, e[m]["mean_difference"]) for o, e in stats[suite]["paired"].items() if m in e]
        y = np.arange(len(items))[::-1]
        for yi, (_, c) in zip(y, items, strict=True):
            ax.errorbar(c["value"], yi, xerr=[[c["value"] - c["low"]], [c["high"] - c["value"]]],
                        fmt="o", color="C0", capsize=3)
        ax.axvline(0.0, color="grey", lw=1, ls="--")
        ax.set_yticks(y, [o for o, _ in items])
        better = "lower" if m == "collision_rate" else "higher"
        ax.set_title(f"{suite}: {LABELS[m]}\n{base} − row ({better} is better for {base})", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = atomic_write_with(path, lambda f: fig.savefig(f, format="png", dpi=110))
    plt.close(fig)
    return path


def _meta() -> dict[str, str]:
    return {"command": "python " + " ".join(sys.argv),
            "machine": machine(),
            "python": platform.python_version(), "numpy": np.__version__}


def write_stats(suites: Mapping[str, Sequence[RouteResult]], results_dir: str | os.PathLike,
                stem: str, *, meta: Mapping[str, Any] | None = None,
                n_resamples: int = N_RESAMPLES, seed: int = 0,
                compared: Sequence[str] | None = None, title: str = "Table 2") -> dict[str, Path]:
    """``<stem>.json`` (statistics + per-route rows per suite) and ``<stem>.md``; ``compared``:
    the rows paired with SEMI (None: every registered method, ``paired.compared_methods``; or
    the ablation rows)."""
    meta = {**_meta(), **(meta or {})}
    stats = {s: suite_summary(rs, n_resamples=n_resamples, seed=seed, compared=compared)
             | {"routes": [r.to_dict() for r in rs]} for s, rs in suites.items()}
    both = "clean" in suites and "confounded" in suites  # the recovery of SW's confounded loss
    conf = confusion(suites["clean"], suites["confounded"], n_resamples=n_resamples, seed=seed) if both else None
    losses = row_losses(suites["clean"], suites["confounded"], n_resamples=n_resamples, seed=seed) if both else None
    # how the confounder changes the way a test ends (a copycat stops: blocked; or brakes more: fewer collisions)
    ends = {m: row_losses(suites["clean"], suites["confounded"], metric=m, n_resamples=n_resamples, seed=seed)
            for m in LOSS_ENDINGS} if both else {}
    preset = stem.removeprefix("table2_").removesuffix("_stats").removesuffix("_ablations")
    source = ", ".join(x for x in (meta.get("recomputed_from"), meta.get("root")) if x)
    md = [f"# {title}: paired statistics ({preset} preset)", "", f"Command: `{meta['command']}`  ",
          f"Machine: {meta['machine']}" + (f"  \nPer-route results: `{source}`" if source else ""), ""]
    power = compared is None  # the SEMI - SW power analysis belongs to the main table
    md += [summary_markdown(v, title=f"{s} suite", power=power) for s, v in stats.items()]
    md += row_losses_markdown(losses) if losses else []
    for m, e in ends.items():
        md += row_losses_markdown(e, metric=f"% of tests ended {m.replace('vehicle_', 'by a vehicle ')}", scale=100.0)
    md += confusion_markdown(conf) if conf is not None else []
    res = Path(results_dir)
    res.mkdir(parents=True, exist_ok=True)
    plot = plot_paired(stats, res / f"{stem}_paired.png", title=f"{title} ({preset}): paired "
                       "differences, 95 % bootstrap CIs")
    if plot is not None:
        md += [f"![paired differences]({plot.name})", ""]
    profile = save_performance_profiles({s: v["performance_profile"] for s, v in stats.items()},
                                        res / f"{stem}_profile.png", title=f"{title} ({preset}): performance "
                                        "profiles of the driving score, 95 % crossed-bootstrap bands")
    if profile is not None:
        md += [f"![performance profiles of the driving score]({profile.name})", ""]
    body = {"meta": meta, "suites": stats} | ({"losses": losses, "losses_by_ending": ends, "confusion": conf} if conf is not None else {})
    out = {"json": write_json_atomic(res / f"{stem}.json", body),
           "markdown": atomic_write(res / f"{stem}.md", "\n".join(md) + "\n")}
    return out | ({"plot": plot} if plot is not None else {}) | ({"profile": profile} if profile is not None else {})


def main(argv: Sequence[str]) -> dict[str, Path]:
    keys = key_values(argv, {"root": None, "results": str(RESULTS), "preset": None,
                             "resamples": N_RESAMPLES, "seed": 0, "rows": None}, "table2_stats")
    if not keys["root"]:
        raise SystemExit("table2_stats: root=<table2 run directory or stats JSON> is required")
    roots = []
    for r in (r for r in keys["root"].split(",") if r):
        if any(c in r for c in "*?["):  # a pattern: e.g. every per-seed stats file of a preset
            if not (hits := sorted(glob.glob(r))):
                raise SystemExit(f"table2_stats: root pattern {r!r} matches no file")
            roots += [Path(h) for h in hits]
        else:
            roots.append(Path(r))
    sources, commands, presets = [], [], []
    for root in roots:
        if not root.exists():
            raise SystemExit(f"table2_stats: root {str(root)!r} does not exist (a table2 run "
                             "directory <out_dir>/<preset> or a stats JSON)")
        if root.suffix == ".json":
            suites, old = load_stats(root)
            presets.append(root.stem.removeprefix("table2_").removesuffix("_stats"))
            commands.append(old.get("command"))
        else:
            suites = load_run(root)
            presets.append(root.name)
        sources.append(suites)
    suites = merge_sources(sources)
    if keys["rows"]:  # some rows only (e.g. a row that has not run every seed yet is left out)
        keep = {r for r in str(keys["rows"]).split(",") if r}
        have = {r.method for rs in suites.values() for r in rs}
        if missing := sorted(keep - have):
            raise SystemExit(f"table2_stats: rows {missing} are in no source; they hold {sorted(have)}")
        suites = {s: [r for r in rs if r.method in keep or r.method in BASELINES] for s, rs in suites.items()}
    preset = (keys["preset"] or presets[0]).removesuffix("_ablations")
    jsons = [str(r) for r in roots if r.suffix == ".json"]
    meta = {"recomputed_from": ", ".join(jsons), "original_command": " | ".join(c or "?" for c in commands)} if jsons else {}
    if dirs := [str(r) for r in roots if r.suffix != ".json"]:
        meta["root"] = ", ".join(dirs)
    main_rows, ablated, names = split_ablations(suites)
    opts = {"meta": meta, "n_resamples": int(keys["resamples"]), "seed": int(keys["seed"])}
    paths = {}
    only_ablations = all(r.suffix == ".json" and r.stem.endswith("_ablations") for r in roots)
    if any(main_rows.values()) and not only_ablations:
        paths = write_stats(main_rows, keys["results"], f"table2_{preset}_stats", **opts)
        print(paths["markdown"].read_text(encoding="utf-8"))
    if ablated:
        ab = write_stats(ablated, keys["results"], f"table2_{preset}_ablations", compared=names,
                         title="SEMI ablations", **opts)
        print(ab["markdown"].read_text(encoding="utf-8"))
        paths |= {f"ablations_{k}": v for k, v in ab.items()}
    return paths


if __name__ == "__main__":
    main(sys.argv[1:])
