"""The README's headline table, generated from the committed Table 2 statistics files.

Why generated: a number lives in one results file (``benchmarks/results/table2_*_stats.json``,
written by ``benchmarks/table2.py`` and merged by ``benchmarks/table2_stats.py``); the README
shows it, and ``tests/test_readme.py`` fails when the two disagree. The headline is the decisive
experiment: the paper's recipe (behaviour cloning alone, Table 1's hyper-parameters) on the clean
suite and on the confounded suite that is proven to confuse SW (``confusion_start_test``), each
seed its own collection, dataset and VQ-VAE, with the reference rows and SEMI − row as a paired
interval. A claim needs both tests: the two-level bootstrap interval (``evaluation/paired.py``)
excludes 0 *and* a seed-level paired t-test (the per-seed mean differences, df = seeds − 1) gives
p < 0.05.

    python benchmarks/headline.py            # rewrite the generated blocks in README.md
    python benchmarks/headline.py --check    # exit 1 if README.md differs from the files
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from semi_torchrl.evaluation.driving_score import score_routes
from semi_torchrl.evaluation.metrics import RouteResult
from semi_torchrl.evaluation.paired import BASELINE
from semi_torchrl.evaluation.rollout import BASELINES, reference_results
from semi_torchrl.evaluation.seed_level import seed_test

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
START, END = "<!-- headline:start -->", "<!-- headline:end -->"
# The confounded-suite design the README shows: the last of the designs tried (docs/results.md,
# "Designs tried", lists each with its numbers). Its merged per-seed runs (both suites: the
# headline table and the confusion block read the same file), its copycat probes (SEMI's was run
# later, on the same protocol) and whether a mask can hide the light, per seed.
DESIGN = {
    "preset": "confusion_start_test", "what": "10 Hz control, the tests started braked",
    "cap": "a 600-frame cap (60 s)", "stats": "benchmarks/results/table2_confusion_start_test_stats.json",
    "note": "Its demonstrations and VQ-VAEs are `confusion_10hz`'s (SW's and the CNN's policies too, "
            "re-tested); every row is probed with free starts, as trained.",
    "copycat": ("benchmarks/results/copycat_confusion_10hz.json", "benchmarks/results/copycat_confusion_10hz_semi.json"),
    "light": "benchmarks/results/light_masking_10hz.json",
}
SUITES = ("clean", "confounded")  # the headline's columns: the suites' keys in DESIGN["stats"]
CONFUSION_START, CONFUSION_END = "<!-- confusion:start -->", "<!-- confusion:end -->"
CONFUSION_TARGET = 15.0  # driving-score points SW should lose to the confounder (the suite's design goal)
TRAIN_TOWN = "central"
VERSUS = "sw"  # the verdict's row: the paper's claim is SEMI against the same sequence model unmasked


def _scored(suite: dict[str, Any]) -> list[RouteResult]:
    rows = [RouteResult.from_dict(r) for r in suite["routes"]]
    return score_routes(rows, reference_results(rows))


def _mean(xs: list[float]) -> float:
    return sum(xs) / len(xs) if xs else math.nan


def _ci(x: dict[str, float], signed: bool = False) -> str:
    f = "{:+.1f}" if signed else "{:.1f}"
    if x["low"] == x["high"] == x["value"]:  # a reference row: the same on every resample
        return f.format(x["value"])
    return f"{f.format(x['value'])} [{f.format(x['low'])}, {f.format(x['high'])}]".replace("-", "−")


def _p(p: float) -> str:
    return "p < 0.01" if p < 0.01 else f"p = {p:.2f}"


def _verdict(diff: dict[str, float], p: float) -> str:
    if diff["low"] > 0 and p < 0.05:
        return "SEMI better"
    if diff["high"] < 0 and p < 0.05:
        return "SEMI worse"
    return "no claim"


def headline(root: Path = ROOT) -> str:
    """The Markdown between the README's markers: one table, a legend and the verdict."""
    rel = DESIGN["stats"]
    data = json.loads((root / rel).read_text(encoding="utf-8"))
    suites = {name: (data["suites"][name], _scored(data["suites"][name])) for name in SUITES}
    clean = suites["clean"][0]
    methods = [m for m in clean["headline"] if m not in BASELINES] + [m for m in BASELINES if m in clean["headline"]]
    head = ["row"]
    for name in suites:
        head += [f"{name}: driving score [95 % CI]", f"{name}: `{TRAIN_TOWN}` / unseen towns",
                 f"{name}: SEMI − row [95 % CI], seed-level p"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    verdicts = {}
    for m in methods:
        cells = [f"**{m}**" if m == BASELINE else m]
        for name, (body, rows) in suites.items():
            if m not in body["headline"]:
                cells += ["not run", "", ""]
                continue
            own = [r for r in rows if r.method == m and r.driving_score is not None]
            train = _mean([r.driving_score for r in own if r.town == TRAIN_TOWN])
            unseen = _mean([r.driving_score for r in own if r.town != TRAIN_TOWN])
            cells += [_ci(body["headline"][m]["driving_score"]), f"{train:.1f} / {unseen:.1f}"]
            paired = body["paired"].get(m, {}).get("driving_score")
            if paired is None:
                cells.append("")
                continue
            t = seed_test(rows, BASELINE, m)  # per-seed mean differences, df = seeds − 1
            p, n = t.p, t.n_seeds
            diff = paired["mean_difference"]
            cells.append(f"{_ci(diff, signed=True)}, {_p(p)}")
            verdicts[(name, m)] = (diff, p, n)
        lines.append("| " + " | ".join(cells) + " |")
    sizes = {name: f"{b['design'][BASELINE]['tests']} tests per row ({len(b['design'][BASELINE]['seeds'])} seeds "
                   "× 3 routes × 5 towns)" for name, (b, _) in suites.items() if BASELINE in b["design"]}
    size = (next(iter(sizes.values())) if len(set(sizes.values())) == 1
            else "; ".join(f"{name}: {text}" for name, text in sizes.items()))
    sw = [f"{name} {_ci(d, signed=True)}, {_p(p)}" for (name, m), (d, p, _) in verdicts.items() if m == VERSUS]
    calls = {name: _verdict(d, p) for (name, m), (d, p, _) in verdicts.items() if m == VERSUS}
    said = {"SEMI better": "SEMI is better", "SEMI worse": "SW is better", "no claim": "no difference is established"}
    lead = "SEMI beats SW" if "SEMI better" in calls.values() and "SEMI worse" not in calls.values() \
        else "SEMI does not beat SW"
    verdict = lead + ": " + "; ".join(f"on the {n} suite {said[c]}" for n, c in calls.items())
    src = f"[{Path(rel).stem}]({rel.replace('.json', '.md')})"
    return "\n".join([
        *lines, "",
        f"Driving score: route completion × infraction penalties, 0–100; `stop` (full brake) scores 0 "
        f"and the expert 100. {size}, "
        f"the mean over tests; intervals: two-level bootstrap over seeds and routes. "
        f"Files: {src}; generated by `python benchmarks/headline.py`.", "",
        f"**Verdict: {verdict}** (SEMI − SW: {'; '.join(sw)}; a claim needs the interval to "
        "exclude 0 and the seed-level test p < 0.05).",
    ])


def _loss_cell(e: dict[str, Any]) -> str:
    b, t = e["loss"]["bootstrap"], e["loss"]["seed_level"]
    p = "" if t["p"] is None else f", {_p(t['p'])}"
    return _ci({k: b[k] for k in ("value", "low", "high")}, signed=True) + p


def _effect(row: dict[str, Any] | None) -> str:
    """A row's copycat brake effect on the current frame; on the whole window where probed."""
    if not row or row.get("brake_effect") is None:
        return "not probed"
    w = row.get("brake_effect_window")
    return f"{row['brake_effect']:+.3f}" + ("" if w is None else f"; {w:+.3f}")


def confusion_block(root: Path = ROOT) -> str:
    """The Markdown between the confusion markers: does the confounded suite confound? For
    ``DESIGN``: each row's own clean − confounded loss (``losses`` of the merged
    stats file), its copycat probe effect, and the verdict by the same rule as the table above
    (both intervals above 0), plus the target the suite was designed for (SW loses >= 15
    points), and SEMI's recovery fraction where SEMI ran."""
    design = DESIGN
    stats_f, light_f, copy_fs = design["stats"], design["light"], design["copycat"]
    data = json.loads((root / stats_f).read_text(encoding="utf-8"))
    probe = {}  # each row from the probe file that holds it
    for f in copy_fs:
        probe.update(json.loads((root / f).read_text(encoding="utf-8"))["rows"])
    losses = data["losses"]
    head = ["row", "clean: driving score", "confounded", "loss: clean − confounded [95 % CI], seed-level p",
            f"`{TRAIN_TOWN}` loss", "unseen towns' loss", "copycat brake effect: current frame; window"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, g in losses.items():
        lines.append(f"| {m} | {g['Total']['clean']:.1f} | {g['Total']['confounded']:.1f} | {_loss_cell(g['Total'])} | "
                     f"{_loss_cell(g[TRAIN_TOWN])} | {_loss_cell(g['unseen'])} | {_effect(probe.get(m))} |")
    conf_only = data["suites"]["confounded"].get("headline", {})
    for m, row in probe.items():  # rows run on the confounded suite alone (for the probe): no loss to show
        if m not in losses and m in conf_only:
            lines.append(f"| {m} | not run | {conf_only[m]['driving_score']['value']:.1f} | | | | {_effect(row)} |")
    sw = losses[VERSUS]["Total"]
    seeds, tests = sw["n_seeds"], sw["n_tests"]
    big = sw["loss"]["bootstrap"]["value"] >= CONFUSION_TARGET
    said = ("established" if sw["established"] else "not established") + (
        f", and {'at least' if big else 'below'} the {CONFUSION_TARGET:.0f} points the suite was designed for")
    light = list(json.loads((root / light_f).read_text(encoding="utf-8"))["seeds"].values())
    lit = [x for x in light if x.get("lit_frames")]
    mean = lambda k: sum(x[k] for x in lit) / len(lit)  # noqa: E731
    masking = (f"Over {len(lit)} seeds the light's AUC for \"the expert brakes > 0.1\" is "
               f"{sum(x['strength']['auc'] for x in lit) / len(lit):.2f}, the VQ-VAE reconstructs it "
               f"(recall {mean('recall'):.2f}), and a semantic mask at p = {lit[0]['mask_prob']} drops every "
               f"code covering it in {mean('removal_semantic_all'):.2f} of the masks, at least half of it in "
               f"{mean('removal_semantic'):.2f}.") if lit else ""
    src = ", ".join(f"[{Path(f).stem}]({f.replace('.json', '.md')})" for f in (light_f, stats_f, *copy_fs))
    ends = data.get("losses_by_ending", {})
    ending = ""
    if all(VERSUS in ends.get(k, {}) for k in ("blocked", "vehicle_collision")):
        b, v = ends["blocked"][VERSUS]["Total"], ends["vehicle_collision"][VERSUS]["Total"]
        pc = lambda e: f"{100 * e['clean']:.0f} % → {100 * e['confounded']:.0f} %"  # noqa: E731
        ending = (f" How SW's tests end, clean → confounded: blocked {pc(b)}, by a vehicle collision {pc(v)} "
                  f"(seed-level p {b['loss']['seed_level']['p']:.2f} and {v['loss']['seed_level']['p']:.2f})")
        both = b["confounded"] > b["clean"] and v["confounded"] < v["clean"]
        ending += (": with the light it stops more and collides less, and the driving score nets the two."
                   if both else ".")
    copy = ""
    if BASELINE in probe and VERSUS in probe:  # does masking shrink the copy? per seed, same routes
        a, b = (dict(zip(probe[m]["seeds"], probe[m]["brake_effect_per_seed"], strict=True)) for m in (BASELINE, VERSUS))
        common = sorted(set(a) & set(b))
        more = sum(a[k] > b[k] for k in common)
        copy = (f" SEMI's copycat brake effect is larger than SW's in {more} of {len(common)} seeds "
                f"({probe[BASELINE]['brake_effect']:+.3f} against {probe[VERSUS]['brake_effect']:+.3f}): "
                f"the masks {'do not shrink' if more * 2 >= len(common) else 'shrink'} the copy.")
    decisive = []
    groups = data.get("confusion", {}).get("groups", {})
    if BASELINE in groups.get("Total", {}).get("fraction", {}):  # SEMI ran on the confounded suite
        cells, recovers = [], None
        num = lambda x: f"{x:.2f}".replace("-", "−")  # noqa: E731
        for g, label in (("Total", "all towns"), (TRAIN_TOWN, f"`{TRAIN_TOWN}`"), ("unseen", "unseen towns")):
            frac = groups.get(g, {}).get("fraction", {}).get(BASELINE)
            if not frac or frac["value"] is None:  # SW's loss there is not established
                cells.append(f"{label} not measurable (an interval of SW's loss there reaches 0)")
                continue
            b, fl = frac["bootstrap"], frac["fieller"]
            bounded = bool(fl.get("bounded"))
            fieller = f"[{num(fl['low'])}, {num(fl['high'])}]" if bounded else "unbounded"
            cells.append(f"{label} {num(frac['value'])} [{num(b['low'])}, {num(b['high'])}] (seed-level {fieller})")
            if g == "Total":  # the claim, by the same rule as every other: both intervals above 0
                recovers = b["low"] > 0 and bounded and fl["low"] > 0
        lead = ("SEMI recovers part of SW's loss: both intervals of its recovery fraction are above 0"
                if recovers else "SEMI does not fix this confounder: no recovery is established over all towns")
        decisive = ["", f"**{lead}.** Recovery fraction (SEMI_conf − SW_conf) / (SW_clean − SW_conf), 1 = all of "
                    "SW's loss recovered, 0 = none, with its bootstrap [95 % CI] and a seed-level Fieller "
                    "interval: " + "; ".join(cells) + "."]
    return "\n".join([
        *lines, "",
        f"The `{design['preset']}` preset ({design['what']}): behaviour cloning alone, each seed its own "
        f"collection, dataset and VQ-VAE, {design['cap']}; {tests} tests per row ({seeds} seeds × 3 routes × 5 towns), paired by "
        f"test across the suites. Copycat brake effect: the policy's brake with the brake light drawn on "
        f"minus off, on the same state, on the current frame and on every frame of a sequence policy's "
        f"window (`recipes/copycat.py`). {design.get('note', '')} {masking} Files: {src}.".replace("  ", " "), "",
        f"**The confounder's cost to SW: {_loss_cell(sw)}: {said}.**{ending}{copy}", *decisive,
    ])


def render(readme: str, table: str, start: str = START, end: str = END) -> str:
    """``readme`` with the text between the markers ``start`` and ``end`` replaced by ``table``."""
    if start not in readme or end not in readme:
        raise ValueError(f"README.md lacks the markers {start} ... {end}")
    before, rest = readme.split(start, 1)
    _, after = rest.split(end, 1)
    return f"{before}{start}\n{table}\n{end}{after}"


def render_all(readme: str, root: Path = ROOT) -> str:
    """Every generated block of ``readme``: the headline table, and the confusion block where
    the README has its markers."""
    out = render(readme, headline(root))
    if CONFUSION_START in out:
        out = render(out, confusion_block(root), CONFUSION_START, CONFUSION_END)
    return out


def main(argv: Sequence[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    if unknown := [a for a in argv if a != "--check"]:
        print(f"headline: unknown argument(s) {unknown}; use --check or nothing", file=sys.stderr)
        return 2
    current = README.read_text(encoding="utf-8")
    new = render_all(current)
    if "--check" in argv:
        if new != current:
            print("README.md's headline table differs from the results files: "
                  "run python benchmarks/headline.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
