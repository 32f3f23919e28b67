"""The README's headline table, generated from the committed Table 2 statistics files.

Why generated: a number lives in one results file (``benchmarks/results/table2_*_stats.json``,
written by ``benchmarks/table2.py``); the README shows it, and ``tests/test_readme.py`` fails
when the two disagree. The table is Table 2 of the paper's protocol (``reduced`` preset:
behaviour cloning alone, 3 training seeds, 3 routes in each of the 5 towns) on the clean and the
confounded suite, with the reference rows and SEMI − row as a paired interval. A claim needs
both tests: the two-level bootstrap interval (``evaluation/paired.py``) excludes 0 *and* a
seed-level paired t-test (the per-seed mean differences, df = seeds − 1) gives p < 0.05.

    python benchmarks/headline.py            # rewrite the table in README.md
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
SOURCES = {"clean": "benchmarks/results/table2_reduced_stats.json",
           "confounded": "benchmarks/results/table2_reduced_confounded_stats.json"}
START, END = "<!-- headline:start -->", "<!-- headline:end -->"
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
    suites = {}
    for name, rel in SOURCES.items():
        data = json.loads((root / rel).read_text(encoding="utf-8"))
        (body,) = data["suites"].values()
        suites[name] = (body, _scored(body), rel)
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
        for name, (body, rows, _) in suites.items():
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
    design = clean["design"][BASELINE]
    tests, seeds = design["tests"], len(design["seeds"])
    sw = [f"{name} {_ci(d, signed=True)}, {_p(p)}" for (name, m), (d, p, _) in verdicts.items() if m == VERSUS]
    calls = {name: _verdict(d, p) for (name, m), (d, p, _) in verdicts.items() if m == VERSUS}
    said = {"SEMI better": "SEMI is better", "SEMI worse": "SW is better", "no claim": "no difference is established"}
    lead = "SEMI beats SW" if "SEMI better" in calls.values() and "SEMI worse" not in calls.values() \
        else "SEMI does not beat SW"
    verdict = lead + ": " + "; ".join(f"on the {n} suite {said[c]}" for n, c in calls.items())
    src = ", ".join(f"[{name}]({rel.replace('.json', '.md')})" for name, (_, _, rel) in suites.items())
    return "\n".join([
        *lines, "",
        f"Driving score: route completion × infraction penalties, 0–100; `stop` (full brake) scores 0 "
        f"and the expert 100. {tests} tests per row ({seeds} training seeds × 3 routes × 5 towns), "
        f"the mean over tests; intervals: two-level bootstrap over seeds and routes. "
        f"Files: {src}; generated by `python benchmarks/headline.py`.", "",
        f"**Verdict: {verdict}** (SEMI − SW: {'; '.join(sw)}; a claim needs the interval to "
        "exclude 0 and the seed-level test p < 0.05).",
    ])


def render(readme: str, table: str) -> str:
    """``readme`` with the text between the markers replaced by ``table``."""
    if START not in readme or END not in readme:
        raise ValueError(f"README.md lacks the markers {START} ... {END}")
    before, rest = readme.split(START, 1)
    _, after = rest.split(END, 1)
    return f"{before}{START}\n{table}\n{END}{after}"


def main(argv: Sequence[str]) -> int:
    if any(a in ("-h", "--help") for a in argv):
        print(__doc__)
        return 0
    if unknown := [a for a in argv if a != "--check"]:
        print(f"headline: unknown argument(s) {unknown}; use --check or nothing", file=sys.stderr)
        return 2
    current = README.read_text(encoding="utf-8")
    new = render(current, headline())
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
