"""What a table2 preset costs before it runs: its task graph, each task's time and the wall time
on N workers (``benchmarks/table2.py dry_run=true``).

Why: the full preset is days of stage time, and how much of it parallel machines absorb depends
on the graph (each seed's collection → VQ-VAE → encoding gates that seed's policies; the
reference rows gate nothing), not on the sum. A time is *measured* (a committed ``table2_*.json``
of the same preset ran the same stage of the same row at the same work) or *estimated*: a
measured time × the work ratio, from the measurement nearest in work, named by its file and
``stage_seconds`` key so a reader can open it. The work of a stage:

* ``collect``: frames; ``encode``: frames × BEV pixels; ``vqvae``: steps × batch × BEV pixels;
* ``policy`` and a retrain: BC steps × batch; a DAgger round: its driven frames;
* ``select``: candidates × validation routes × training towns × cap;
* ``evaluate`` and a reference row: routes × towns × cap (each town's own cap when
  ``eval.max_steps`` is null; routes that end earlier make this an upper bound), × the measured
  price of ``batch_invariant`` where the measurement's setting differs (``BATCH_INVARIANT``);
* ``report``: the measured time as it is (no video in any preset).

A worker is one machine like the one that measured the stage (the committed results: 2 cores);
the wall time on N is the list schedule of the graph (ready tasks longest path first), between
max(critical path, total / N) and the total. No stage has a GPU measurement (the training
benchmarks' ``gpu`` is null): the GPU column says so rather than guessing a speed-up.
"""

from __future__ import annotations

import heapq
import json
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from semi_torchrl.envs.towns import eval_towns, get_town
from semi_torchrl.evaluation.rollout import BASELINES
from semi_torchrl.methods import get_method
from semi_torchrl.pipeline.rounds import post_bc_stages
from semi_torchrl.utils.config import ConfigError
from semi_torchrl.utils.io import atomic_write, write_json_atomic
from semi_torchrl.utils.results import machine

__all__ = ["Task", "Measurement", "BATCH_INVARIANT", "NO_GPU", "stage_work", "build_graph",
           "load_measurements", "estimate", "schedule", "critical_path", "cost_report", "dry_run"]

# The batch-invariant evaluation's price (frames/s of the plain batch over the invariant one,
# both batch 8 on 2 cores): benchmarks/results/bench_eval_invariant.json, rows 2 and 3.
BATCH_INVARIANT = {"factor": 69.46892478598922 / 62.747347520961874,
                   "source": "benchmarks/results/bench_eval_invariant.json"}
NO_GPU = "no GPU measurement"


@dataclass(frozen=True)
class Task:
    """One stage of one run directory: ``name`` is ``<suite>/<run dir>/<stage>`` (a reference
    row: ``<suite>/baseline_<name>``), ``key`` its ``stage_seconds`` key in the results files."""

    name: str
    suite: str
    stage: str
    row: str | None  # the method or ablation row; None for the shared data stages and the baselines
    seed: int | None
    key: str
    deps: tuple[str, ...] = ()
    work: float = 1.0
    seconds: float | None = None  # None: no measurement of this stage at all
    source: str = ""


@dataclass(frozen=True)
class Measurement:
    """One ``stage_seconds`` entry of a committed results file, per task (divided by the count)."""

    path: str
    key: str
    seconds: float  # per task
    work: float
    machine: str
    preset: str


def _cap_routes(job: Any, towns: Sequence[str], routes: int) -> float:
    cap = job.eval.max_steps
    return float(sum(routes * (int(cap) if cap else get_town(t).max_steps) for t in towns))


def stage_work(job: Any, stage: str) -> float:
    """The work of ``stage`` under the main-job config ``job`` (the module docstring's units)."""
    p, v, e = job.policy.train, job.vqvae.train, job.eval
    towns = list(e.towns) if e.towns else eval_towns()
    if stage == "collect":
        return float(job.collect.frames)
    if stage == "encode":
        return float(job.collect.frames) * float(job.bev_size) ** 2
    if stage == "vqvae":
        return float(v.steps) * float(v.batch_size) * float(job.bev_size) ** 2
    if stage == "policy" or stage.startswith("retrain_seed"):
        return float(p.steps) * float(p.batch_size)
    if stage.startswith("dagger"):
        return float(job.dagger.frames)
    if stage == "select":
        d = job.dagger
        cands = 1 + int(d.rounds) + len(list(d.get("select_seeds") or []))
        return cands * _cap_routes(job, list(job.collect.towns), int(d.get("select_routes", 10)))
    if stage == "evaluate":
        # absent from results older than the key: those evaluated batched (stages._NEUTRAL)
        price = BATCH_INVARIANT["factor"] if e.get("batch_invariant", False) else 1.0
        return _cap_routes(job, towns, int(e.num_routes)) * price
    if stage.startswith("baseline_"):
        return _cap_routes(job, towns, int(e.num_routes))
    return 1.0  # report


def _row_job(cfg: Any, row: str | None, seed: int | None) -> DictConfig:
    over = cfg.ablation_rows[row] if row and row in (cfg.get("ablation_rows") or {}) else {}
    return OmegaConf.merge(cfg.job, over, {"seed": int(seed or 0)})


def build_graph(cfg: DictConfig, rows: Mapping[str, Sequence[tuple[str, str, Any]]]) -> list[Task]:
    """Every task of the composed table2 config ``cfg`` whose suites' rows are ``rows``
    (``{suite: [(row name, method, overrides)]}``, table2's ``_rows_of``), in run order, with
    its dependencies and work (no times yet)."""
    seeds = [int(s) for s in cfg.seeds]
    per_data, per_seed = bool(cfg.data_per_seed), bool(cfg.data_per_seed or cfg.vqvae_per_seed)
    tasks: list[Task] = []
    for suite in rows:
        def add(run: str, stage: str, deps: Iterable[str], row: str | None, seed: int | None, key: str,
                job: Any, suite: str = suite) -> str:
            name = f"{suite}/{run}/{stage}" if run else f"{suite}/{stage}"
            tasks.append(Task(name, suite, stage, row, seed, key, tuple(deps), stage_work(job, stage)))
            return name

        job, encoded, collected = cfg.job, {}, {}
        shared = f"{suite}/shared"
        if not per_data:
            c = add("", "collect", (), None, None, f"{shared}/collect", job)
            collected = dict.fromkeys(seeds, c)
        if not per_seed:
            v = add("", "vqvae", (c,), None, None, f"{shared}/vqvae", job)
            encoded = dict.fromkeys(seeds, add("", "encode", (v,), None, None, f"{shared}/encode", job))
        for s in seeds if per_seed else ():
            run = f"data_s{s}" if per_data else f"vqvae_s{s}"
            if per_data:
                collected[s] = add(run, "collect", (), None, s, f"{shared}/collect", job)
            v = add(run, "vqvae", (collected[s],), None, s, f"{shared}/vqvae", job)
            encoded[s] = add(run, "encode", (v,), None, s, f"{shared}/encode", job)
        for row, method, _ in rows[suite]:
            for s in seeds:
                rj = _row_job(cfg, row, s)
                prev = encoded[s] if get_method(method).needs_vqvae else collected[s]
                run, key = f"{row}_s{s}", f"{suite}/{row}"
                # DAgger rounds chain; each retrain follows the last round; select weighs them all
                last = dagger = add(run, "policy", (prev,), row, s, f"{key}/policy", rj)
                cands = [last]
                for stage in (n for n, _ in post_bc_stages(rj)):
                    deps = tuple(cands) if stage == "select" else (dagger,) if stage.startswith("retrain") else (last,)
                    name = add(run, stage, deps, row, s, f"{key}/{stage}", rj)
                    if stage.startswith("dagger"):
                        last = dagger = name
                    elif stage == "select":
                        last = name
                    cands.append(name)
                for stage in ("evaluate", "report"):
                    last = add(run, stage, (last,), row, s, f"{key}/{stage}", rj)
        for b in BASELINES:
            add("", f"baseline_{b}", (), None, None, f"{suite}/eval/{b}", job)
    return tasks


def _count(config: Mapping[str, Any], key: str) -> int:
    """How many tasks a results file's ``stage_seconds[key]`` sums (table2 adds up every seed)."""
    _, run, stage = key.split("/", 2)
    seeds = len(config.get("seeds") or [0])
    if run == "eval":
        return 1
    if run != "shared":
        return seeds
    per = config.get("data_per_seed") if stage == "collect" else (
        config.get("data_per_seed") or config.get("vqvae_per_seed"))
    return seeds if per else 1


def load_measurements(root: str | Path) -> list[Measurement]:
    """Every stage time the committed table2 results under ``root`` hold, per task, with the
    work its own config gave that stage (files without ``stage_seconds`` are skipped)."""
    root = Path(root)
    out = []
    for path in sorted(root.rglob("table2_*.json")):
        try:
            meta = json.loads(path.read_text()).get("meta") or {}
        except (OSError, ValueError):
            continue
        config, seconds = meta.get("config"), meta.get("stage_seconds")
        if not config or not seconds:
            continue
        cfg = OmegaConf.create(config)
        for key, total in seconds.items():
            suite, run, stage = key.split("/", 2)
            stage = f"baseline_{stage}" if run == "eval" else stage
            row = run if run not in ("shared", "eval") else None
            try:
                work = stage_work(_row_job(cfg, row, 0), stage)
            except Exception:  # noqa: BLE001 (an older file's config lacks a key: not a measurement)
                continue
            out.append(Measurement(str(path), key, float(total) / _count(config, key), work,
                                   str(meta.get("machine", "unknown")), str(config.get("preset"))))
    return out


def _rel(path: str) -> str:
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return p.name


def _level(t: Task, m: Measurement, methods: Mapping[str, str]) -> int | None:
    """How near measurement ``m`` is to task ``t`` (0 best; None: not a measurement of it)."""
    suite, run, _ = m.key.split("/", 2)
    same = suite == t.suite
    if run == t.key.split("/", 2)[1]:
        return 0 if same else 1
    if t.row and run == methods.get(t.row, t.row):
        return 2 if same else 3
    return None


def estimate(tasks: Sequence[Task], measured: Sequence[Measurement], preset: str,
             methods: Mapping[str, str] | None = None) -> list[Task]:
    """Each task's seconds from the measurement nearest to it: the same stage of the same row
    and suite first, then the same row in the other suite, then the row's method (an ablation
    measured as its SEMI run); within one level the nearest work (log ratio), and of several
    equally near (the seeds of a per-seed preset, each its own file) the median time per work,
    so one slow draw does not set the estimate. Measured: the same stage of the same row, suite
    and preset at the same work; a task no file measured keeps ``seconds=None``."""
    methods = methods or {}
    by_stage: dict[str, list[Measurement]] = {}
    for m in measured:
        suite, run, stage = m.key.split("/", 2)
        by_stage.setdefault(f"baseline_{stage}" if run == "eval" else stage, []).append(m)
    out = []
    for t in tasks:
        cands = [(lv, abs(math.log(t.work / m.work)) if m.work > 0 and t.work > 0 else math.inf, m.path, m)
                 for m in by_stage.get(t.stage, []) if (lv := _level(t, m, methods)) is not None]
        if not cands:
            out.append(replace(t, seconds=None, source="no measurement of this stage"))
            continue
        best = min(c[:2] for c in cands)
        tied = sorted((c for c in cands if c[0] == best[0] and math.isclose(c[1], best[1], abs_tol=1e-9)),
                      key=lambda c: (c[3].seconds / c[3].work if c[3].work else c[3].seconds, c[2]))
        lv, _, _, m = tied[(len(tied) - 1) // 2]
        ratio = t.work / m.work if m.work else 1.0
        same = lv == 0 and m.preset == preset and math.isclose(ratio, 1.0, rel_tol=1e-9)
        kind = "measured" if same else f"estimated ×{ratio:.3g} from"
        out.append(replace(t, seconds=m.seconds * ratio, source=f"{kind} {_rel(m.path)} [{m.key}]"))
    return out


def _seconds(t: Task) -> float:  # a task no file measured counts 0 s (reported as such)
    return t.seconds or 0.0


def _check(tasks: Sequence[Task]) -> dict[str, Task]:
    by = {t.name: t for t in tasks}
    if len(by) != len(tasks):
        raise ValueError("tasks: duplicate task names")
    for t in tasks:
        if missing := [d for d in t.deps if d not in by]:
            raise ValueError(f"task {t.name!r}: unknown dependencies {missing}; tasks name only tasks in the graph")
    return by


def _levels(tasks: Sequence[Task]) -> dict[str, float]:
    """Each task's longest path to the end of the graph, itself included (its priority)."""
    by, kids = _check(tasks), {t.name: [] for t in tasks}
    for t in tasks:
        for d in t.deps:
            kids[d].append(t.name)
    level: dict[str, float] = {}
    state: dict[str, int] = {}
    for root in by:
        stack = [(root, False)]
        while stack:
            n, done = stack.pop()
            if done:
                level[n] = _seconds(by[n]) + max((level[k] for k in kids[n]), default=0.0)
                state[n] = 2
                continue
            if state.get(n) == 2:
                continue
            if state.get(n) == 1:
                raise ValueError(f"tasks: a dependency cycle through {n!r}")
            state[n] = 1
            stack.append((n, True))
            stack += [(k, False) for k in kids[n] if state.get(k) != 2]
    return level


def critical_path(tasks: Sequence[Task]) -> float:
    """The longest chain of dependent tasks' seconds: no number of workers finishes sooner."""
    return max(_levels(tasks).values(), default=0.0)


def schedule(tasks: Sequence[Task], workers: int) -> tuple[float, dict[str, float]]:
    """The list schedule on ``workers`` identical workers: whenever one is free it starts the
    ready task with the longest path to the end (ties: graph order). Returns (makespan, each
    task's start time)."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    level, by = _levels(tasks), {t.name: t for t in tasks}
    order = {t.name: i for i, t in enumerate(tasks)}
    waiting = {t.name: len(set(t.deps)) for t in tasks}
    kids: dict[str, list[str]] = {t.name: [] for t in tasks}
    for name, d in ((t.name, d) for t in tasks for d in set(t.deps)):
        kids[d].append(name)
    ready = [(-level[n], order[n], n) for n, w in waiting.items() if w == 0]
    heapq.heapify(ready)
    running: list[tuple[float, int, str]] = []
    start: dict[str, float] = {}
    now, free = 0.0, workers
    while ready or running:
        while free and ready:
            _, i, n = heapq.heappop(ready)
            start[n] = now
            heapq.heappush(running, (now + _seconds(by[n]), i, n))
            free -= 1
        now, _, n = heapq.heappop(running)
        free += 1
        for k in kids[n]:
            waiting[k] -= 1
            if waiting[k] == 0:
                heapq.heappush(ready, (-level[k], order[k], k))
    return now, start


def _hm(s: float) -> str:
    return f"{s / 3600:.2f} h" if s >= 3600 else f"{s / 60:.1f} min"


def cost_report(tasks: Sequence[Task], workers: Sequence[int], meta: Mapping[str, Any]) -> tuple[dict, list[str]]:
    """The JSON payload and Markdown lines of a costed graph on each of ``workers``."""
    total, cp = sum(map(_seconds, tasks)), critical_path(tasks)
    rows = [{"workers": n, "wall_s": round(schedule(tasks, n)[0], 1),
             "lower_bound_s": round(max(cp, total / n), 1), "gpu": NO_GPU} for n in workers]
    unknown = [t.name for t in tasks if t.seconds is None]
    n_meas = sum(t.source.startswith("measured") for t in tasks)
    payload = {"meta": dict(meta), "total_s": round(total, 1), "critical_path_s": round(cp, 1),
               "schedule": rows, "unmeasured": unknown, "batch_invariant_price": BATCH_INVARIANT,
               "tasks": [asdict(t) | {"deps": list(t.deps), "gpu": NO_GPU} for t in tasks]}
    md = [f"# Cost of table2's {meta.get('preset')} preset (dry run: nothing ran)", "",
          f"Command: `{meta.get('command')}`  ", f"Machine: {meta.get('machine')}", "",
          f"{len(tasks)} tasks: {n_meas} measured, {len(tasks) - n_meas - len(unknown)} estimated, "
          f"{len(unknown)} without any measurement (counted as 0 s). Total work {_hm(total)}; "
          f"critical path {_hm(cp)}. A worker is one machine like the one that measured the stage "
          f"(see each task's source); GPU: {NO_GPU} for any stage.", "",
          "| workers | wall time (list schedule) | lower bound max(critical path, total / N) | GPU |",
          "|---|---|---|---|"]
    md += [f"| {r['workers']} | {_hm(r['wall_s'])} | {_hm(r['lower_bound_s'])} | {NO_GPU} |" for r in rows]
    stages: dict[str, list[float]] = {}
    for t in tasks:
        stages.setdefault(t.stage.rstrip("0123456789"), []).append(_seconds(t))
    md += ["", "| stage | tasks | total | per task |", "|---|---|---|---|"]
    md += [f"| {k} | {len(v)} | {_hm(sum(v))} | {_hm(sum(v) / len(v))} |" for k, v in stages.items()]
    md += ["", "Estimates scale a measured time by the work (semi_torchrl/pipeline/cost_model.py): not by "
           "model size, and an evaluation by its frame cap (routes ending sooner make it an upper bound).",
           "", "Where each cited stage time was measured (the source column below):", ""]
    md += [f"- `{p}`: {m}" for p, m in (meta.get("sources") or {}).items()]
    md += ["", "| task | depends on | work | s | source |", "|---|---|---|---|---|"]
    md += [f"| {t.name} | {', '.join(t.deps) or '-'} | {t.work:.4g} | "
           f"{'?' if t.seconds is None else f'{t.seconds:.0f}'} | {t.source} |" for t in tasks]
    return payload, md


def dry_run(cfg: DictConfig, rows: Mapping[str, Sequence[tuple[str, str, Any]]]) -> dict:
    """table2's ``dry_run=true``: print the costed graph of ``cfg`` and, when ``dry_run_out``
    names a file stem, write ``<stem>.md`` and ``<stem>.json`` there; nothing else is written."""
    workers = [int(n) for n in cfg.dry_run_workers]
    if not workers or any(n < 1 for n in workers):
        raise ConfigError(f"dry_run_workers must list ints >= 1, got {workers!r}")
    tasks = build_graph(cfg, rows)
    methods = {r: m for rs in rows.values() for r, m, _ in rs}
    measured = load_measurements(cfg.results)
    tasks = estimate(tasks, measured, str(cfg.preset), methods)
    cited = {_rel(m.path): m.machine for m in measured if any(_rel(m.path) + " " in t.source for t in tasks)}
    meta = {"command": "python " + " ".join(sys.argv), "preset": str(cfg.preset), "machine": machine(),
            "measurements": f"every table2_*.json under {cfg.results} with stage_seconds",
            "sources": dict(sorted(cited.items()))}
    payload, md = cost_report(tasks, workers, meta)
    print("\n".join(md))
    if cfg.get("dry_run_out"):
        stem = Path(cfg.dry_run_out)  # the .md to write (its .json beside it); ".md" may be left out
        stem = stem.with_suffix("") if stem.suffix == ".md" else stem
        write_json_atomic(stem.with_name(stem.name + ".json"), payload)
        atomic_write(stem.with_name(stem.name + ".md"), "\n".join(md) + "\n")
    return payload
