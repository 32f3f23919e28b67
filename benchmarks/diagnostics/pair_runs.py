"""Two main-job runs paired over the same evaluation routes: A − B with bootstrap intervals.

    python benchmarks/diagnostics/pair_runs.py a=runs/new/results.json \
        b=benchmarks/results/semi_bc_default/results.json \
        label_a="class_weight_power 1.0" label_b="0.75" out=runs/pair_x.json
    python benchmarks/diagnostics/pair_runs.py a=... b=... town=central   # one town's routes
    python benchmarks/diagnostics/pair_runs.py --help                    # the keys and defaults

Why: one main-job draw moves a town's driving score by 7-14 points, so "run A scored higher"
says little; the same routes driven by both policies give a paired difference whose interval
covers the routes (``evaluation/paired.py``: routes resampled within towns; one training seed
per run, so the seed term is absent). Run A's expert rows are the route-completion yardstick
of both (the expert drives the same routes alike); the two runs must share their evaluation
routes (``pair`` names any missing test).

Read the interval as "these two *trained policies* differ on these routes", not as "config A
beats config B": the same default config trained twice from fresh clones, on hosts with
different CPU kernel ISAs (README "Reproducing a number bit for bit"), differed by −12.8
[−21.3, −4.4] driving score over its 50 routes (``benchmarks/results/evidence_training_draws.md``).
A config effect needs several draws per side (table2's seeds, ``benchmarks/table2_stats.py``).

Keys: ``a``, ``b`` (each a run's ``results.json`` or ``routes.jsonl``), ``label_a``, ``label_b``
(their names in the table), ``method`` (whose rows are paired, default ``semi``), ``town`` (that
town's routes only; empty: every town), ``out`` (write it as JSON and the same name with
``.md``; empty: print only). ``pair_runs(a, b, ...)`` does the same from Python.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from semi_torchrl.evaluation.paired import summary
from semi_torchrl.evaluation.report import load_results
from semi_torchrl.utils.config import key_values
from semi_torchrl.utils.io import atomic_write

DEFAULTS = {"a": "", "b": "", "label_a": "A", "label_b": "B", "method": "semi", "town": "", "out": ""}


def _args(argv: Sequence[str]) -> dict[str, str]:
    out = key_values(argv, DEFAULTS, "python benchmarks/diagnostics/pair_runs.py", usage=__doc__)
    for k in ("a", "b"):
        if not out.get(k) or not Path(out[k]).is_file():
            raise SystemExit(f"pair_runs: {k}={out.get(k)!r} must be a run's results.json (or routes.jsonl)")
    return out


def pair_runs(a: str, b: str, method: str = "semi", town: str = "", n_resamples: int = 2000) -> dict:
    """``method``'s rows of run ``a`` against run ``b``'s on the same routes (A − B); ``town``:
    that town's routes only (empty: every town)."""
    ra, rb = load_results(a), load_results(b)
    if town:
        ra, rb = [r for r in ra if r.town == town], [r for r in rb if r.town == town]
    rows_a = [r for r in ra if r.method == method]
    rows_b = [dataclasses.replace(r, method="run_b") for r in rb if r.method == method]
    for path, rows in ((a, rows_a), (b, rows_b)):
        if not rows:  # else summary() would skip the pair and leave no difference to report
            raise ValueError(f"no {method!r} rows in {path}" + (f" for town {town!r}" if town else ""))
    ref = [r for r in ra if r.method == "expert"]
    return summary(rows_a + rows_b, reference=ref or None, baseline=method, compared=("run_b",),
                   power_against="none", n_resamples=n_resamples)


def _fmt(c: dict) -> str:
    return f"{c['value']:+.2f} [{c['low']:+.2f}, {c['high']:+.2f}]"


def main(argv: Sequence[str]) -> dict:
    """The paired table of the command line's two runs, printed and written to ``out``."""
    args = _args(argv)
    s = pair_runs(args["a"], args["b"], args["method"], args["town"])
    p = s["paired"]["run_b"]
    where = f", {args['town']} only" if args["town"] else ""
    lines = [f"# {args['label_a']} − {args['label_b']} ({args['method']}{where}, paired over the same routes)", "",
             f"A: `{args['a']}`; B: `{args['b']}`. Command: `python benchmarks/diagnostics/pair_runs.py {shlex.join(argv)}`", "",
             "The interval covers the routes, not the training chain: two trainings of one config "
             "differed by −12.8 [−21.3, −4.4] driving score over 50 routes "
             "(benchmarks/results/evidence_training_draws.md).", "",
             "| metric | pairs | mean difference A − B [95 % CI] | Total difference A − B [95 % CI] |",
             "|---|---|---|---|"]
    for k, e in p.items():
        lines.append(f"| {k} | {e['n_pairs']} | {_fmt(e['mean_difference'])} | {_fmt(e['total_difference'])} |")
    md = "\n".join(lines) + "\n"
    print(md)
    if args["out"]:
        out = Path(args["out"])
        atomic_write(out, json.dumps({"a": args["a"], "b": args["b"], "labels": [args["label_a"], args["label_b"]],
                                      "stats": s}, indent=1))
        atomic_write(out.with_suffix(".md"), md)
    return s


if __name__ == "__main__":
    main(sys.argv[1:])
