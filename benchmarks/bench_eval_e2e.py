"""``recipes/evaluate.py`` end to end, one worker against two: what a user waits for.

What is timed: the whole user command, each run a fresh interpreter (so imports, the worker
pool's start-up, the report and the interpreter's exit all count),

    python recipes/evaluate.py expert=true num_routes=16 max_steps=300 towns=[central] \\
        video=false out_dir=<tmp> parallel=false num_workers=1      # and parallel=true num_workers=2

the two variants alternating, ``repeats`` runs each, from the launch of the process to its exit;
with ``ceiling`` (the default) a third variant alternates with them: ``workers`` separate
one-worker commands on consecutive shares of the routes (``first_route``), started together and
timed to the last exit: what two processes give on the host with no pool at all.
Reported: the median wall time of each, their ratio (target: 2 workers >= 1.7x 1), and the
median time of each phase. The phases come from the stamps the recipe writes to the file named
by the environment variable ``SEMI_TORCHRL_EVAL_TIMINGS`` (``recipes/evaluate.py``):

* ``interpreter``: launch to the recipe's first line (Python's own start);
* ``imports``: the recipe's imports (torch, torchrl, highway-env, this package...);
* ``setup``: the config, the rows (checkpoints; none here) and the route plan;
* ``startup``: with workers, from the drive's start to every worker having begun a shard;
* ``rollout``: the routes driven (with workers: from then to the last shard's results);
* ``report``: ``report.md``, ``results.json`` and the ``<metric>.png`` plots;
* ``exit``: the recipe's last line to the process's exit (the interpreter's teardown).

Where the imports go: one more interpreter runs the recipe's imports under ``python -X
importtime`` (``recipes/evaluate.py --help``, which imports everything and stops), and each
module's own time is summed by top-level package (``imports_by_package``): one run, so a
split of the phase, not a second measurement of it.

Every run's ``routes.jsonl`` must hold the same lines as the first run's (in finishing order,
which workers change, so compared as sorted lines): the benchmark stops with an error if not.

    python benchmarks/bench_eval_e2e.py                  # writes benchmarks/results/bench_eval_e2e.*
    python benchmarks/bench_eval_e2e.py routes=2 max_steps=10 repeats=1 warmup=false out=runs/b  # quick
    python benchmarks/bench_eval_e2e.py --help

Keys and defaults: ``BenchEvalE2EConfig`` below.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from omegaconf import OmegaConf

from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe
from semi_torchrl.utils.results import run_meta, write_results

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
TIMINGS_ENV = "SEMI_TORCHRL_EVAL_TIMINGS"  # recipes/evaluate.py's switch
PHASES = ("interpreter", "imports", "setup", "startup", "rollout", "report", "exit")


@dataclass
class BenchEvalE2EConfig:
    routes: int = 16  # num_routes of the evaluated command
    max_steps: int = 300  # max_steps of the evaluated command
    town: str = "central"  # towns=[town]
    workers: int = 2  # num_workers of the parallel variant (against parallel=false num_workers=1)
    repeats: int = 3  # runs of each variant, alternating
    warmup: bool = True  # one untimed 1-route, 1-step run first (the page cache, the .pyc files)
    out: str | None = None  # results folder (null: benchmarks/results)
    name: str = "bench_eval_e2e"  # results file stem
    keep: str | None = None  # keep each run's output folder here (null: deleted after the check)
    # also time `workers` separate one-worker interpreters started together, each on its share of
    # the routes (first_route): what two processes on this host give with no pool at all
    ceiling: bool = True


def command(out_dir: str | os.PathLike, *, routes: int, max_steps: int, town: str, workers: int,
            first_route: int = 0) -> list[str]:
    """The user command, with one variant's ``parallel`` / ``num_workers`` (and, for a part of
    the ``ceiling`` variant, its ``first_route``)."""
    mode = ["parallel=true", f"num_workers={workers}"] if workers > 1 else ["parallel=false", "num_workers=1"]
    part = [f"first_route={first_route}"] if first_route else []
    return [sys.executable, "recipes/evaluate.py", "expert=true", f"num_routes={routes}",
            f"max_steps={max_steps}", f"towns=[{town}]", "video=false", f"out_dir={out_dir}", *mode, *part]


def phases(launch: float, exited: float, stamps: dict[str, float]) -> dict[str, float]:
    """A run's wall time cut at the recipe's stamps (module docstring); the phases sum to it."""
    drive = stamps["drive_start"]
    ready = stamps.get("workers_ready", drive)  # in-process: no start-up
    # the recipe's last lines (printing the report) count as the report
    cuts = [launch, stamps["start"], stamps["imports"], drive, ready, stamps["drive_end"], stamps["end"], exited]
    return {p: b - a for p, a, b in zip(PHASES, cuts[:-1], cuts[1:], strict=True)}


def _wait_group(pgid: int, timeout_s: float = 120.0) -> None:
    """Until no process of the run's process group is left (ProcessLookupError: it is empty)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.02)


def run_group(jobs: list[tuple[list[str], Path]]) -> tuple[float, list[dict[str, float]], float]:
    """Fresh interpreters started together: (wall seconds from the launch to the last exit, each
    one's phases, lingering seconds).

    The wall ends when the last recipe process exits, as a shell prompt returns; the pool's
    forkserver exits after it (its own interpreter teardown): that tail is ``lingering``, and
    the next run starts only once it is gone, so runs never overlap."""
    logs, procs, stamps = [], [], []
    launch = time.time()
    for cmd, out_dir in jobs:
        stamps.append(out_dir.parent / f"{out_dir.name}.timings.json")
        logs.append(open(out_dir.parent / f"{out_dir.name}.log", "w", encoding="utf-8"))  # noqa: SIM115
        procs.append(subprocess.Popen(cmd, cwd=ROOT, env={**os.environ, TIMINGS_ENV: str(stamps[-1])},
                                      stdout=logs[-1], stderr=subprocess.STDOUT, start_new_session=True))
    exits: dict[int, float] = {}
    try:
        while len(exits) < len(procs):  # each one's own exit time (a wait in turn would blur them)
            for i, proc in enumerate(procs):
                if i not in exits and proc.poll() is not None:
                    exits[i] = time.time()
            time.sleep(0.005)
    finally:
        for f in logs:
            f.close()
    last = max(exits.values())
    for proc in procs:
        _wait_group(proc.pid)
    gone = time.time()
    for (cmd, _), proc, f in zip(jobs, procs, logs, strict=True):
        if proc.returncode != 0:
            tail = Path(f.name).read_text(encoding="utf-8", errors="replace").strip()[-2000:]
            raise RuntimeError(f"{' '.join(cmd[1:])} exited {proc.returncode}: {tail}")
    phs = [phases(launch, exits[i], json.loads(stamps[i].read_text(encoding="utf-8"))) for i in range(len(jobs))]
    return last - launch, phs, gone - last


def run_once(cmd: list[str], out_dir: Path) -> tuple[float, dict[str, float], float]:
    """One fresh interpreter: (wall seconds from launch to its exit, phases, lingering seconds)."""
    wall, (ph,), linger = run_group([(cmd, out_dir)])
    return wall, ph, linger


def import_breakdown(top: int = 8) -> dict[str, float]:
    """Seconds of the recipe's imports by top-level package (``-X importtime``'s self times,
    summed), the ``top`` largest and the rest as ``other``; ``total`` is their sum."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "recipes/evaluate.py", "--help"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"recipes/evaluate.py --help exited {proc.returncode}: {proc.stderr[-2000:]}")
    per: dict[str, float] = {}
    for line in proc.stderr.splitlines():
        if not line.startswith("import time:") or "self [us]" in line:
            continue
        self_us, _cum, name = line[len("import time:"):].split("|", 2)
        pkg = name.strip().split(".")[0]
        per[pkg] = per.get(pkg, 0.0) + int(self_us) / 1e6
    ranked = sorted(per.items(), key=lambda kv: -kv[1])
    out = dict(ranked[:top])
    out["other"] = sum(v for _, v in ranked[top:])
    out["total"] = sum(per.values())
    return out


def _routes(out_dir: Path) -> list[str]:
    return sorted(ln for ln in (out_dir / "routes.jsonl").read_text(encoding="utf-8").splitlines() if ln.strip())


def _check(cfg: BenchEvalE2EConfig) -> None:
    for key in ("routes", "max_steps", "repeats"):
        if getattr(cfg, key) < 1:
            raise ConfigError(f"{key}={getattr(cfg, key)} is out of range: allowed >= 1")
    if cfg.workers < 2:
        raise ConfigError(f"workers={cfg.workers} is out of range: allowed >= 2 (compared with 1)")


def bench(cfg: BenchEvalE2EConfig, work: Path) -> dict:
    """Every run, alternating; the medians, the ratio and whether all routes agree."""
    kw = dict(routes=cfg.routes, max_steps=cfg.max_steps, town=cfg.town)
    variants = {"1 worker": 1, f"{cfg.workers} workers": cfg.workers}
    if cfg.ceiling:
        variants[f"{cfg.workers} interpreters"] = -cfg.workers  # run as `ceiling_jobs`
    if cfg.warmup:
        warm = work / "warmup"
        run_once(command(warm, **{**kw, "routes": 1, "max_steps": 1}, workers=1), warm)
    runs: dict[str, list[dict]] = {v: [] for v in variants}
    first: list[str] | None = None
    for k in range(cfg.repeats):
        for v, w in variants.items():
            dest = work / f"{v.replace(' ', '_')}_{k}"
            load = os.getloadavg()[0]
            if w > 0:
                wall, ph, linger = run_once(command(dest, **kw, workers=w), dest)
                lines = _routes(dest)
            else:
                jobs = ceiling_jobs(dest, kw, -w)
                wall, phs, linger = run_group(jobs)
                ph = max(phs, key=lambda p: sum(p.values()))  # the part that ended last
                lines = sorted(ln for _, d in jobs for ln in _routes(d))
            if first is None:
                first = lines
            elif lines != first:
                raise RuntimeError(f"{dest}/routes.jsonl differs from the first run's: the variants must "
                                   "drive the same routes bit for bit")
            runs[v].append({"wall_s": wall, "phases_s": ph, "lingering_s": linger, "load_1min_before": load})
            print(json.dumps({"variant": v, "repeat": k, "wall_s": round(wall, 2), "lingering_s": round(linger, 2),
                              **{p: round(s, 2) for p, s in ph.items()}}), flush=True)
    med = {v: {"wall_s": statistics.median(r["wall_s"] for r in rs),
               "phases_s": {p: statistics.median(r["phases_s"][p] for r in rs) for p in PHASES},
               "lingering_s": statistics.median(r["lingering_s"] for r in rs)}
           for v, rs in runs.items()}
    names = list(variants)
    one, many = med[names[0]]["wall_s"], med[names[1]]["wall_s"]
    # each repeat's runs ran back to back: their ratio shows how far the host's speed moved
    pairs = [a["wall_s"] / b["wall_s"] for a, b in zip(runs[names[0]], runs[names[1]], strict=True)]
    out = {"runs": runs, "median": med, "ratio": one / many, "pair_ratios": pairs, "routes_identical": True,
           "routes_per_run": len(first or []), "imports_by_package": import_breakdown()}
    if cfg.ceiling:
        out["ceiling_ratio"] = one / med[names[2]]["wall_s"]
    return out


def ceiling_jobs(dest: Path, kw: dict, parts: int) -> list[tuple[list[str], Path]]:
    """``parts`` one-worker commands on consecutive shares of the routes (``first_route``)."""
    n, jobs, start = kw["routes"], [], 0
    for j in range(parts):
        size = n // parts + (1 if j < n % parts else 0)
        if size:
            d = dest.parent / f"{dest.name}_part{j}"
            jobs.append((command(d, **{**kw, "routes": size}, workers=1, first_route=start), d))
        start += size
    return jobs


def markdown(meta: dict, res: dict, cfg: BenchEvalE2EConfig) -> list[str]:
    variants = list(res["median"])
    lines = [
        "# bench_eval_e2e", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}  ",
        f"Load average (1 min) before the runs: {meta['load_before']:.2f}, after: {meta['load_after']:.2f}", "",
        f"Timed, each run a fresh interpreter from launch to exit: `{meta['timed_command']}` with "
        f"`parallel=false num_workers=1` and with `parallel=true num_workers={cfg.workers}`, alternating, "
        f"{cfg.repeats} runs each; medians. Every run's `routes.jsonl` held the same "
        f"{res['routes_per_run']} lines.", "",
        f"**{variants[1]} vs {variants[0]}: {res['ratio']:.2f}x end to end** (target >= 1.7x)", "",
        *([f"The ceiling, {variants[2]} (each `parallel=false num_workers=1` on its consecutive share of the "
           f"routes by `first_route`, started together, timed to the last exit; its phases are the last "
           f"one's): {res['ceiling_ratio']:.2f}x the one worker. That is what two processes give on this host "
           "with no pool at all, each paying its own imports; the pool's gap to it is what the pool costs.", ""]
          if "ceiling_ratio" in res else []),
        "| variant | wall (s) | " + " | ".join(PHASES) + " | after the exit |",
        "|---|---|" + "---|" * (len(PHASES) + 1),
    ]
    for v in variants:
        m = res["median"][v]
        lines.append(f"| {v} | {m['wall_s']:.1f} | " + " | ".join(f"{m['phases_s'][p]:.2f}" for p in PHASES)
                     + f" | {m['lingering_s']:.2f} |")
    lines += ["", "Every run's wall time (s), in order: " + "; ".join(
        f"{v}: " + ", ".join(f"{r['wall_s']:.1f}" for r in res["runs"][v]) for v in variants) + "."]
    pairs = res["pair_ratios"]
    lines += ["", f"Ratio within each repeat (its two runs back to back): {', '.join(f'{p:.2f}' for p in pairs)} "
              f"(min {min(pairs):.2f}, max {max(pairs):.2f}). Every run's phases are in the .json (`runs`): "
              "the rollouts are what moves with the host's speed, the fixed costs (imports, report, "
              "exit) stay, so a host whose one core runs faster gives a lower ratio."]
    imp = res["imports_by_package"]
    lines += ["", f"The recipe's imports by package (s, `python -X importtime recipes/evaluate.py --help`, one run, "
              f"{imp['total']:.2f} s in all): " + ", ".join(f"{k} {v:.2f}" for k, v in imp.items() if k != "total")
              + ". Most of it is the libraries' own: tensordict imports torch._dynamo (sympy among it), "
              "highway-env imports pandas and matplotlib, torchrl imports ray (urllib3 among it) whenever "
              "it is installed."]
    lines += ["", "Phases (s, medians, so they need not sum to the median wall): module docstring of "
              "benchmarks/bench_eval_e2e.py. *After the exit*: how long the run's other processes (the "
              "pool's forkserver, tearing down its interpreter) outlived it; not in the wall time, "
              "and the next run started after it."]
    return lines


def main(argv: Sequence[str]) -> None:
    composed = compose_config(CONFIGS, "bench_eval_e2e", argv, schema=BenchEvalE2EConfig)
    cfg: BenchEvalE2EConfig = OmegaConf.to_object(composed)
    _check(cfg)
    out = Path(cfg.out) if cfg.out else RESULTS
    work = Path(cfg.keep) if cfg.keep else Path(tempfile.mkdtemp(prefix="bench_eval_e2e_"))
    work.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()[0]
    try:
        res = bench(cfg, work)
    finally:
        if not cfg.keep:
            shutil.rmtree(work, ignore_errors=True)
    timed = " ".join(command("<tmp>", routes=cfg.routes, max_steps=cfg.max_steps, town=cfg.town, workers=1)[1:-2])
    meta = run_meta("benchmarks/bench_eval_e2e.py", config=OmegaConf.to_container(composed),
                    timed_command=f"python {timed}", load_before=load_before, load_after=os.getloadavg()[0],
                    target="2 workers >= 1.7x 1 worker, end to end, on a quiet 2-core host")
    write_results(out, cfg.name, {"meta": meta, **res}, markdown(meta, res, cfg))
    print(f"{list(res['median'])[1]} vs 1 worker: {res['ratio']:.2f}x; wrote {out / cfg.name}.json/.md", flush=True)


if __name__ == "__main__":
    run_recipe(main)
