"""table2 on a local Ray instance against the local backend, end to end: what ``backend=ray``
buys on one machine, and what Ray's own start-up costs.

What is timed: the whole table2 command, a fresh interpreter and a fresh ``out_dir`` each run,

    python benchmarks/table2.py --config-name smoke suites=[clean] methods=[sw,cnn] seeds=[0,1] \\
        job.threads=1 job.policy.train.steps=3000 out_dir=<tmp> results=<tmp>    # + backend=ray

so one data task, the reference rows and four training + evaluation runs: the local backend
runs them one after the other, Ray runs the four runs two at a time on the two CPUs (each task
trains with one thread: ``job.threads=1`` on both sides, so the policies are the same). The
two backends alternate, ``repeats`` runs each; reported: the median wall time of each and their
ratio (target: Ray >= 1.5x local), and apart, Ray's start-up: ``ray.init`` of a new local
instance (the graph's ``ray_startup_s``) and the first task's round trip on a fresh worker (a
worker process importing this package), measured in its own interpreter.

Every run's per-route results (the sorted lines of each routes file) must equal the first
run's, and the merged statistics too: the benchmark stops with an error if not.

    python benchmarks/bench_table2_ray.py          # writes benchmarks/results/bench_table2_ray.*
    python benchmarks/bench_table2_ray.py steps=20 repeats=1 out=runs/b   # quick
    python benchmarks/bench_table2_ray.py --help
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
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe
from semi_torchrl.utils.results import run_meta, write_results

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).resolve().parent / "results"
CONFIGS = Path(__file__).resolve().parent / "configs"
BACKENDS = ("local", "ray")
# Ray's start-up in its own interpreter: a new local instance, then one task on a fresh worker
# (which imports semi_torchrl, as every graph task's worker does)
_STARTUP = """
import json, time
t0 = time.perf_counter()
import ray
ray.init(num_cpus={cpus}, include_dashboard=False)
t1 = time.perf_counter()
import semi_torchrl.distributed.graph as g
ray.get(ray.remote(g._new_starts).remote({log!r}, 0), timeout=600)
t2 = time.perf_counter()
print(json.dumps({{"init_s": t1 - t0, "first_task_s": t2 - t1}}))
"""


@dataclass
class BenchTable2RayConfig:
    methods: list[str] = field(default_factory=lambda: ["sw", "cnn"])
    seeds: list[int] = field(default_factory=lambda: [0, 1])  # runs = methods x seeds (>= 4 for the target)
    # BC steps per run (job.policy.train.steps): at the smoke preset's tiny nets 500 steps take
    # seconds and the fixed costs (interpreters, Ray's start-up) decide the ratio (about 1x)
    steps: int = 3000
    cpus: int = 2  # the local Ray instance's CPUs (ray.init(num_cpus=...)) for the start-up row
    repeats: int = 2  # runs of each backend, alternating
    out: str | None = None  # results folder (null: benchmarks/results)
    name: str = "bench_table2_ray"


def command(out: Path, cfg: BenchTable2RayConfig, backend: str) -> list[str]:
    return [sys.executable, "benchmarks/table2.py", "--config-name", "smoke", "suites=[clean]",
            f"methods=[{','.join(cfg.methods)}]", f"seeds=[{','.join(map(str, cfg.seeds))}]", "job.threads=1",
            f"job.policy.train.steps={cfg.steps}", f"out_dir={out / 'w'}", f"results={out / 'res'}",
            f"backend={backend}"]


def _sorted_routes(suites: dict) -> dict:
    """The stats' per-suite route lists in a fixed order: they follow the routes files, whose
    line order is the order parallel evaluation workers finished in."""
    for body in suites.values():
        body["routes"] = sorted(body["routes"], key=lambda r: json.dumps(r, sort_keys=True))
    return suites


def outcome(out: Path) -> dict:
    """Per-route results of every routes file (sorted lines) and the merged statistics."""
    suite = out / "w" / "smoke" / "clean"
    files = sorted([suite / "baselines.jsonl", *suite.glob("*_s*/eval/routes.jsonl")])
    stats = _sorted_routes(json.loads((out / "res" / "table2_smoke_stats.json").read_text())["suites"])
    return {"routes": {str(p.relative_to(suite)): sorted(p.read_text().splitlines()) for p in files}, "stats": stats}


def run_once(cmd: list[str], log: Path) -> float:
    with open(log, "w", encoding="utf-8") as f:
        t0 = time.perf_counter()
        code = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT).returncode
        wall = time.perf_counter() - t0
    if code != 0:
        raise RuntimeError(f"{' '.join(cmd[1:])} exited {code}: {log.read_text()[-2000:]}")
    return wall


def startup(cpus: int, work: Path) -> dict:
    log = work / "starts.jsonl"
    log.touch()
    r = subprocess.run([sys.executable, "-c", _STARTUP.format(cpus=cpus, log=str(log))], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise RuntimeError(f"Ray start-up measurement failed: {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def bench(cfg: BenchTable2RayConfig, work: Path) -> dict:
    runs: dict[str, list[dict]] = {b: [] for b in BACKENDS}
    first = None
    for k in range(cfg.repeats):
        for b in BACKENDS:
            dest = work / f"{b}_{k}"
            load = os.getloadavg()[0]
            wall = run_once(command(dest, cfg, b), work / f"{b}_{k}.log")
            got = outcome(dest)
            if first is None:
                first = got
            elif got != first:
                raise RuntimeError(f"{dest}: its per-route results or statistics differ from the first run's")
            graph = json.loads((dest / "res" / "table2_smoke.json").read_text())["meta"]["graph"]
            runs[b].append({"wall_s": wall, "graph_wall_s": graph["wall_s"], "ray_startup_s": graph["ray_startup_s"],
                            "load_1min_before": load})
            print(json.dumps({"backend": b, "repeat": k, "wall_s": round(wall, 1), "graph": graph}), flush=True)
            shutil.rmtree(dest, ignore_errors=True)
    med = {b: statistics.median(r["wall_s"] for r in rs) for b, rs in runs.items()}
    return {"runs": runs, "median_wall_s": med, "ratio": med["local"] / med["ray"],
            "training_runs": len(cfg.methods) * len(cfg.seeds), "results_identical": True,
            "startup": startup(cfg.cpus, work)}


def markdown(meta: dict, res: dict, cfg: BenchTable2RayConfig) -> list[str]:
    st = res["startup"]
    lines = ["# bench_table2_ray", "", f"Command: `{meta['command'].strip()}`  ", f"Machine: {meta['machine']}  ",
             f"Load average (1 min) before: {meta['load_before']:.2f}, after: {meta['load_after']:.2f}", "",
             f"Timed, each run a fresh interpreter and out_dir: `{meta['timed_command']}` with backend=local and "
             f"backend=ray (a new local Ray instance), alternating, {cfg.repeats} runs each; "
             f"{res['training_runs']} training + evaluation runs, one data task, the reference rows. Every "
             "run gave the same per-route results and statistics.", "",
             f"**backend=ray vs local: {res['ratio']:.2f}x end to end** (target >= 1.5x)", "",
             "| backend | median wall (s) | every run (s) | graph wall (s) | ray.init in the run (s) |",
             "|---|---|---|---|---|"]
    for b, rs in res["runs"].items():
        col = lambda key, fmt, rs=rs: ", ".join(format(r[key], fmt) for r in rs)  # noqa: E731
        lines.append(f"| {b} | {res['median_wall_s'][b]:.1f} | {col('wall_s', '.1f')} | {col('graph_wall_s', '.1f')} "
                     f"| {col('ray_startup_s', '.2f')} |")
    lines += ["", f"Ray's start-up apart (its own interpreter, {cfg.cpus} CPUs): `ray.init` of a new local instance "
              f"{st['init_s']:.1f} s; then the first task on a fresh worker (importing semi_torchrl) "
              f"{st['first_task_s']:.1f} s."]
    return lines


def main(argv: Sequence[str]) -> None:
    composed = compose_config(CONFIGS, "bench_table2_ray", argv, schema=BenchTable2RayConfig)
    cfg: BenchTable2RayConfig = OmegaConf.to_object(composed)
    if cfg.steps < 1 or cfg.repeats < 1 or cfg.cpus < 1 or not cfg.methods or not cfg.seeds:
        raise ConfigError(f"steps, repeats and cpus must be >= 1 and methods, seeds non-empty, got "
                          f"{cfg.steps}, {cfg.repeats}, {cfg.cpus}, {cfg.methods}, {cfg.seeds}")
    out = Path(cfg.out) if cfg.out else RESULTS
    work = Path(tempfile.mkdtemp(prefix="bench_table2_ray_"))
    load_before = os.getloadavg()[0]
    try:
        res = bench(cfg, work)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    timed = " ".join(command(Path("<tmp>"), cfg, "local")[1:-3])
    meta = run_meta("benchmarks/bench_table2_ray.py", config=OmegaConf.to_container(composed),
                    timed_command=f"python {timed}", load_before=load_before, load_after=os.getloadavg()[0],
                    target="backend=ray >= 1.5x local for >= 4 training runs, on a local 2-CPU Ray instance")
    write_results(out, cfg.name, {"meta": meta, **res}, markdown(meta, res, cfg))
    print(f"ray vs local: {res['ratio']:.2f}x; wrote {out / cfg.name}.json/.md", flush=True)


if __name__ == "__main__":
    run_recipe(main)
