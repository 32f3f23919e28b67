"""The comparison of paper Table 2: every method × several seeds, clean and confounded suites.

For each suite (``clean``; ``confounded``: the ego's previous brake command is drawn into the
BEV as a brake light, at collection *and* evaluation, the de Haan / OREO "previous action on
screen" confounder), this script runs the main job's own stages
(``semi_torchrl.pipeline.stages``, the functions ``recipes/semi_bc.py`` runs):

1. ``collect`` and ``vqvae`` + ``encode`` once per suite, in ``<out_dir>/<preset>/<suite>/``;
2. for every method and seed, one main-job run directory ``<suite>/<method>_s<seed>/`` that
   reuses that dataset and VQ-VAE (``dataset_dir=``, ``vqvae_checkpoint=``) and runs
   ``policy`` → ``evaluate`` → ``report``; once it is done, its DAgger rounds' datasets and
   latents (~1 GB per run) are deleted unless ``keep_round_data=true``;
3. the reference rows once per suite: expert (upper bound; its distances are the denominator
   of route completion), zero action (floor) and stop (full brake: never crashes, never
   arrives), every ``BASELINES`` entry;
4. a report per suite and a combined ``benchmarks/results/table2_<preset>.md`` + ``.json`` with
   the command, the machine and the wall time of each stage.

Every stage is resumable the main job's way (markers under ``stages/``; collection and
training resume from their checkpoints, evaluation skips finished routes), so an interrupted
run is continued by re-running the same command, and a finished stage with other settings is
refused. Each unit (a suite's or seed's data, the reference rows, one row and seed) is a task
of one graph (``plan_suite``): ``backend=local`` runs them in turn here, ``backend=ray`` as Ray
tasks, each as soon as its data exists (``semi_torchrl.distributed.graph``).

    python benchmarks/table2.py                          # the reduced preset (about 66 min at 139 raw steps/s)
    python benchmarks/table2.py suites=[clean]           # its clean suite only
    python benchmarks/table2.py suite_methods.confounded=[cnn,oreo,sw,semi,dropout]  # all five there too
    python benchmarks/table2.py --config-name quick      # ~12 min, a first look
    python benchmarks/table2.py --config-name full       # paper scale (hours)
    python benchmarks/table2.py --config-name full dry_run=true  # its task graph and cost; runs nothing
    python benchmarks/table2.py backend=ray job.threads=1  # every run a Ray task (docs/scaling.md)
    python benchmarks/table2.py --config-name reduced_dagger  # + 2 DAgger rounds (161 min of stage
                                                         # time for 4 methods x 3 seeds at 77 raw steps/s)
    # part of a preset writes its own results files (here table2_reduced_dagger_confounded.*); with
    # the preset's stem it is refused before any stage when those files hold rows it would drop:
    python benchmarks/table2.py --config-name reduced_dagger suites=[confounded] results_stem=table2_reduced_dagger_confounded
    python benchmarks/table2.py --help                   # every key (job.* = the main job's)
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
import torchrl  # noqa: E402
from _table2_report import compact, training_md  # noqa: E402  (sibling module: the summaries)
from omegaconf import DictConfig, OmegaConf, open_dict  # noqa: E402
from table2_stats import write_stats  # noqa: E402  (sibling script: the paired statistics)

from semi_torchrl.distributed import check_backend  # noqa: E402
from semi_torchrl.distributed.graph import GRAPH_BACKENDS, GraphError, GraphOptions, Task, run_graph  # noqa: E402
from semi_torchrl.evaluation.report import load_results, report_markdown, write_report  # noqa: E402
from semi_torchrl.evaluation.rollout import BASELINES, reference_results  # noqa: E402
from semi_torchrl.methods import METHODS, get_method  # noqa: E402
from semi_torchrl.pipeline import table2_tasks as tt  # noqa: E402
from semi_torchrl.pipeline.cost_model import dry_run  # noqa: E402
from semi_torchrl.pipeline.recipe_configs import Table2Config  # noqa: E402
from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.io import atomic_write, write_json_atomic  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402

CONFIGS = Path(__file__).resolve().parent / "configs"
SUITES = {"clean": False, "confounded": True}


def _suite_job(cfg: DictConfig, suite: str, root: Path) -> DictConfig:
    """The main-job config of a suite: the brake-light confounder at collection and test (the
    suite's name is checked by ``_rows_of``, which ``run`` calls for every suite first)."""
    job = OmegaConf.merge(cfg.job, {"out_dir": str(root), "progress": False})
    with open_dict(job):  # env_options is an open dict of make_env options
        for section in ("collect", "eval"):
            job[section].env_options["confounded"] = SUITES[suite]
    return job


def data_seed(job: DictConfig, seed: int) -> int:
    """The collection seed of seed ``seed``'s own dataset (``data_per_seed``): the job's
    collection seed plus ``seed``, so seed 0 collects the suite's usual dataset. Collection
    seeds never hit an evaluation route and datasets of two seeds share no routes
    (``data.collection.episode_seed``)."""
    return int(job.collect.seed) + int(seed)


def _rows_of(cfg: DictConfig, suite: str) -> list[tuple[str, str, dict]]:
    """(row name, method, main-job overrides) of every row a suite runs: the methods, then the
    SEMI ablations where ``ablation_suites`` names the suite."""
    if suite not in SUITES:  # before anything reads or writes files for it
        raise ConfigError(f"suites: unknown suite {suite!r}; valid: {', '.join(SUITES)}")
    if unknown := set(cfg.suite_methods) - set(SUITES):
        raise ConfigError(f"suite_methods: unknown suite(s) {sorted(unknown)}; valid: {', '.join(SUITES)}")
    own = cfg.suite_methods.get(suite)
    if own and cfg.methods and list(own) != list(cfg.methods):  # else one would be ignored silently
        raise ConfigError(f"methods={list(cfg.methods)} and suite_methods.{suite}={list(own)} both "
                          f"name the {suite} suite's rows (a preset may set suite_methods); set one, "
                          f"e.g. suite_methods.{suite}={list(cfg.methods)}")
    methods = own or cfg.methods or list(METHODS)
    rows = [(m, get_method(m).name, {}) for m in methods]
    if suite not in cfg.ablation_suites:
        return rows
    for name in cfg.ablations:
        if name in METHODS or name in BASELINES:
            raise ConfigError(f"ablations: {name!r} is a method or baseline name; name the row "
                              "after what it changes, e.g. semi_p03")
        if name not in cfg.ablation_rows:
            raise ConfigError(f"ablations: unknown row {name!r}; ablation_rows has "
                              f"{', '.join(cfg.ablation_rows)} (add one: +ablation_rows.{name}.<key>=<value>)")
        over = OmegaConf.to_container(cfg.ablation_rows[name])
        if "method" in over:
            raise ConfigError(f"ablation_rows.{name}: an ablation is a SEMI run (leave method out)")
        if OmegaConf.merge(cfg.job, over) == cfg.job:  # e.g. semi_p03 with job.policy.train.mask_prob=0.3
            raise ConfigError(f"ablation_rows.{name}: {over} changes nothing, the semi row's job "
                              "already has those values; drop the ablation or move the job's value")
        rows.append((name, "semi", over))
    return rows


def _task_resources(cfg: DictConfig) -> tuple[float, float]:
    """(CPUs, GPUs) a task asks Ray for: ``ray.num_cpus_per_task`` (null: ``job.threads``, what it
    trains with) and ``ray.num_gpus_per_task`` (null: 1 where a training or the evaluation
    device is cuda)."""
    j, r = cfg.job, cfg.ray
    cpus = float(r.num_cpus_per_task) if r.num_cpus_per_task is not None else float(j.threads)
    devices = (j.vqvae.train.device, j.policy.train.device, j.eval.get("device", "cpu"))
    cuda = any(str(d).startswith("cuda") for d in devices)
    gpus = float(r.num_gpus_per_task) if r.num_gpus_per_task is not None else float(cuda)
    return cpus, gpus


def plan_suite(cfg: DictConfig, suite: str, root: Path) -> list[Task]:
    """A suite's tasks: its data (shared, or one per seed), its reference rows, then one run per
    (row, seed), each after the data it trains on. On Ray each task is one worker running its
    stages locally: it collects with ``collect.num_workers`` = its CPUs and, with
    ``eval.batch_invariant``, evaluates in its own process (neither changes a result; without
    it, evaluation shards the routes over ``eval.num_workers`` processes as the local run does,
    past the task's CPUs for that stage)."""
    job = _suite_job(cfg, suite, root)
    job.method = "semi"  # any latent method: the shared stages do not depend on it
    cpus, gpus = _task_resources(cfg)
    if cfg.backend == "ray":
        # with eval.batch_invariant (the default) a route's floats do not depend on the batching,
        # so a task evaluates in its own process; without it, as the local run shards the routes
        over = {"eval": {"parallel": False}} if cfg.job.eval.batch_invariant else {}
        job = OmegaConf.merge(job, {"backend": "local", "collect": {"num_workers": max(1, int(cpus))}}, over)
    per_data = bool(cfg.data_per_seed)
    per_seed = per_data or bool(cfg.vqvae_per_seed)
    seeds = [int(s) for s in cfg.seeds]
    tasks: list[Task] = []
    data_of = dict.fromkeys(seeds, f"{suite}/data")
    if not per_data:
        names = ("collect",) if per_seed else ("collect", "vqvae", "encode")
        tasks.append(Task(f"{suite}/data", tt.data_task, (job, names, f"{suite}/shared"), num_cpus=cpus,
                          num_gpus=gpus))
    if per_seed:  # seed s's VQ-VAE, trained with seed s on the suite's (or seed s's own) dataset
        for s in seeds:
            over = ({"out_dir": str(root / f"data_s{s}"), "collect": {"seed": data_seed(job, s)}}
                    if per_data else {"out_dir": str(root / f"vqvae_s{s}")})
            sj = OmegaConf.merge(job, {"seed": s}, over)
            data_of[s] = f"{suite}/data_s{s}"
            tasks.append(Task(data_of[s], tt.data_task, (sj, ("collect", "vqvae", "encode"), f"{suite}/shared"),
                              deps=() if per_data else (f"{suite}/data",), num_cpus=cpus, num_gpus=gpus))
    tasks.append(Task(f"{suite}/reference", tt.reference_task, (job, str(root), suite), num_cpus=cpus))
    for name, method, over in _rows_of(cfg, suite):
        for seed in seeds:
            run = OmegaConf.merge(job, over, {
                "out_dir": str(root / f"{name}_s{seed}"), "method": method, "seed": seed,
                "eval": dict.fromkeys(BASELINES, False), "report": {"video": False}})
            tasks.append(Task(f"{suite}/{name}_s{seed}", tt.run_task,
                              (run, f"{suite}: {name} seed {seed}", f"{suite}/{name}", bool(cfg.keep_round_data)),
                              deps=(data_of[seed],), num_cpus=cpus, num_gpus=gpus))
    return tasks


def assemble_suite(cfg: DictConfig, suite: str, root: Path, done: dict[str, Any]) -> tuple:
    """A suite's (method rows' + baselines' results, training summaries, ablation rows' results)
    from its finished tasks' results, in the local order (rows, then seeds), and its report."""
    seeds = [int(s) for s in cfg.seeds]
    per_seed = bool(cfg.data_per_seed) or bool(cfg.vqvae_per_seed)
    vqvaes = {s: done[f"{suite}/data_s{s}" if per_seed else f"{suite}/data"]["vqvae"] for s in seeds}
    results, ablated = [], []
    summaries = {"vqvae": vqvaes[seeds[0]].get("metrics"), "policies": {},
                 "vqvae_per_seed": {f"s{s}": v.get("metrics") for s, v in vqvaes.items()}
                 if per_seed else None}
    for name, method, _ in _rows_of(cfg, suite):
        for seed in seeds:
            r = done[f"{suite}/{name}_s{seed}"]
            rows = load_results(r["routes_jsonl"])
            if name == method:
                results += rows
            else:  # an ablation: its run is a SEMI run, its row is named after the ablation
                ablated += [dataclasses.replace(x, method=name) for x in rows]
            summaries["policies"][f"{name}_s{seed}"] = r["policy"]
    results += [r for r in load_results(done[f"{suite}/reference"]["routes_jsonl"]) if r.method in BASELINES]
    write_report(results, root / "report", title=f"Table 2 ({suite} suite)",
                 reference=reference_results(results))
    return results, summaries, ablated


def graph_options(cfg: DictConfig, out: Path) -> GraphOptions:
    """The ``backend`` and ``ray:`` keys checked (before any stage) as the graph's options."""
    if cfg.backend not in GRAPH_BACKENDS:
        raise ConfigError(f"backend: {cfg.backend!r} is not one of {', '.join(GRAPH_BACKENDS)}")
    if cfg.backend == "ray":
        try:
            check_backend("ray")
        except ImportError as err:
            raise ConfigError(str(err)) from None
    r = cfg.ray
    cpus, gpus = _task_resources(cfg)
    if not cpus > 0 or gpus < 0:
        raise ConfigError(f"ray.num_cpus_per_task must be > 0 and ray.num_gpus_per_task >= 0, got {cpus:g} and {gpus:g}")
    try:
        return GraphOptions(address=r.address, max_retries=r.max_retries, start_timeout_s=float(r.start_timeout_s),
                            poll_s=float(r.poll_s), shared_dir=str(out.resolve()))
    except ValueError as err:
        raise ConfigError(str(err)) from None


def run_suites(cfg: DictConfig, out: Path, timings: dict[str, float]) -> tuple[dict[str, tuple], dict]:
    """Every suite's tasks as one graph (``backend``: in turn here, or on Ray as soon as their
    inputs exist); ``{suite: assemble_suite(...)}`` and the graph's own figures."""
    tasks = [t for suite in cfg.suites for t in plan_suite(cfg, suite, out / suite)]
    opts = graph_options(cfg, out)
    if cfg.backend == "ray":
        out.mkdir(parents=True, exist_ok=True)  # every task checks it sees it (a shared filesystem)
    rep = run_graph(tasks, backend=str(cfg.backend), options=opts)
    rep.raise_failures()
    for t in tasks:  # the stages' own wall times, summed per row and stage over its seeds
        for k, v in rep.results[t.name]["timings"].items():
            timings[k] = timings.get(k, 0.0) + v
    graph = {"backend": str(cfg.backend), "tasks": len(tasks), "wall_s": round(rep.wall_s, 1),
             "ray_startup_s": round(rep.startup_s, 2), "retries": rep.retries}
    return {suite: assemble_suite(cfg, suite, out / suite, rep.results) for suite in cfg.suites}, graph


def results_stem(cfg: DictConfig) -> str:
    """The results files' name: ``results_stem``, or ``table2_<preset>`` when it is null."""
    stem = cfg.get("results_stem") or f"table2_{cfg.preset}"
    if not stem.replace("_", "").replace("-", "").isalnum():
        raise ConfigError(f"results_stem: {stem!r} is not a file name; use letters, digits, '_' "
                          "and '-' (e.g. table2_reduced_dagger_confounded)")
    return stem


def _held(path: Path) -> dict[str, tuple[set, set]]:
    """``{suite: (rows, seeds)}`` a results file holds: ``table2_*.json`` (rows under ``suites``,
    seeds in its config) or a stats JSON (its per-route rows, merged ones included)."""
    if not path.exists():
        return {}
    data = json.loads(path.read_text())
    seeds = set(data.get("meta", {}).get("config", {}).get("seeds") or [])
    held = {}
    for suite, body in (data.get("suites") or {}).items():
        if isinstance(body, dict) and "routes" in body:
            # the reference rows run once, as seed 0, whatever the seeds: not a seed of the run
            held[suite] = ({r["method"] for r in body["routes"]},
                           {r["seed"] for r in body["routes"] if r["method"] not in BASELINES})
        else:
            held[suite] = (set(body), seeds)
    return held


def check_results_kept(cfg: DictConfig, stem: str) -> None:
    """Refuse, before any stage, a run whose results files would drop rows or seeds that the
    files at ``results/<stem>*`` hold: a run of part of a preset with the preset's own stem
    would overwrite its committed table, and the stats files may hold
    rows merged from other runs (``table2_stats.py``) that no single run re-creates."""
    if cfg.results_overwrite:
        return
    res, seeds = Path(cfg.results), {int(s) for s in cfg.seeds}
    every = {s: {r for r, _, _ in _rows_of(cfg, s)} | set(BASELINES) for s in cfg.suites}
    main = {s: {r for r in rows if r in METHODS or r in BASELINES} for s, rows in every.items()}
    files = {f"{stem}.json": main, f"{stem}_stats.json": main}
    if any(every[s] != main[s] for s in cfg.suites):  # this run writes the ablations file
        files[f"{stem}_ablations.json"] = every
    lost = []
    for name, new in files.items():
        for suite, (rows, held_seeds) in _held(res / name).items():
            rows_lost = sorted(rows - new.get(suite, set()))
            seeds_lost = sorted(held_seeds - seeds) if suite in new else []
            what = ([f"rows {rows_lost}"] if rows_lost else []) + ([f"seeds {seeds_lost}"] if seeds_lost else [])
            if what:
                lost.append(f"{name}, {suite} suite: {' and '.join(what)}")
    if lost:
        suffix = "_" + "_".join(cfg.suites)
        other = stem + ("_part" if stem.endswith(suffix) else suffix)
        raise ConfigError(f"the results files in {res} hold what this run would not write: "
                          f"{'; '.join(lost)}. Write elsewhere (results_stem=<name>, e.g. {other}, "
                          "or results=<dir>), or pass results_overwrite=true to replace them")


def run(cfg: DictConfig) -> dict[str, Any]:
    stem = results_stem(cfg)  # a bad name fails before hours of stages, not after
    for suite in cfg.suites:  # bad rows, too; and say which rows will run
        print(f"[table2] {suite}: rows {[r[0] for r in _rows_of(cfg, suite)]} x seeds {list(cfg.seeds)}",
              flush=True)
    if cfg.dry_run:  # the task graph and its cost; nothing runs (pipeline/cost_model.py)
        return dry_run(cfg, {suite: _rows_of(cfg, suite) for suite in cfg.suites})
    check_results_kept(cfg, stem)  # nor overwrite rows another run wrote
    torch.set_num_threads(int(cfg.job.threads))
    out = Path(cfg.out_dir) / str(cfg.preset)
    graph_options(cfg, out)  # a bad backend or ray key fails here, before any stage
    timings: dict[str, float] = {}
    start = time.perf_counter()
    try:
        runs, graph = run_suites(cfg, out, timings)
    except OSError as e:  # a full disk (ensure_free_space): say what table2 itself could free
        if e.errno != errno.ENOSPC or not cfg.keep_round_data:
            raise
        raise OSError(errno.ENOSPC, f"{e.strerror}; keep_round_data=true keeps every finished "
                      "run's DAgger round datasets and latents (~1 GB per reduced_dagger run): "
                      "re-running with keep_round_data=false deletes them", e.filename) from e
    reports = {suite: r for suite, (r, _, _) in runs.items()}
    wall = time.perf_counter() - start
    meta = {
        "command": "python " + " ".join(sys.argv), "preset": str(cfg.preset),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "machine": machine(),
        "torch": torch.__version__, "torchrl": torchrl.__version__,
        "wall_time_s": round(wall, 1),  # this invocation (small when every stage was reused)
        "compute_s": round(sum(timings.values()), 1),  # the stages' own wall times, when they ran
        "stage_seconds": {k: round(v, 1) for k, v in timings.items()},
        "graph": graph,  # backend, tasks, the graph's wall time, Ray's start-up, retried tasks
    }
    res_dir = Path(cfg.results)
    summary = {"meta": meta, "suites": {s: compact(r) for s, r in reports.items()},
               "training": {s: sm for s, (_, sm, _) in runs.items()}}
    write_json_atomic(res_dir / f"{stem}.json", summary)
    j = cfg.job
    md = [f"# Table 2 on the town suite ({cfg.preset} preset)", "",
          f"Command: `{meta['command']}`  ", f"Machine: {meta['machine']}; torch {meta['torch']}, "
          f"torchrl {meta['torchrl']}  ", f"Compute time (every stage's own wall time, summed): "
          f"{meta['compute_s'] / 60:.1f} min; this invocation: {wall / 60:.1f} min", "",
          f"Preset: frames {j.collect.frames} in {list(j.collect.towns)} (DART noise "
          f"{j.collect.noise}, episodes ≤ {j.collect.episode_len or 'the town cap'} frames), seeds "
          f"{list(cfg.seeds)}, {j.eval.num_routes} routes/town, cap {j.eval.max_steps}, VQ-VAE "
          f"{j.vqvae.train.steps} steps, BC {j.policy.train.steps} steps; full config in "
          f"`{stem}.json`", ""]
    for suite, results in reports.items():
        md += [report_markdown(results, title=f"{suite} suite",
                               reference=reference_results(results)), ""]
        md += training_md(suite, summary["training"][suite])
    md += ["## Stage wall times (s)", "", "| stage | s |", "|---|---|"]
    md += [f"| {k} | {v:.0f} |" for k, v in meta["stage_seconds"].items()]
    atomic_write(res_dir / f"{stem}.md", "\n".join(md) + "\n")
    # paired bootstrap CIs, IQM / probability of improvement, power: table2_<preset>_stats.*
    write_stats(reports, res_dir, f"{stem}_stats", meta={"command": meta["command"],
                                                         "machine": meta["machine"]})
    ablations = {s: reports[s] + ab for s, (_, _, ab) in runs.items() if ab}
    if ablations:  # each ablation paired with the semi row (and the same reference rows)
        write_stats(ablations, res_dir, f"{stem}_ablations", compared=list(cfg.ablations),
                    meta={"command": meta["command"], "machine": meta["machine"]},
                    title="SEMI ablations")
    print("\n".join(md))
    return summary


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "table2", argv, default="reduced", schema=Table2Config)
    try:
        return run(cfg)
    except GraphError as err:  # tasks failed for good: each named, the finished ones kept
        print(f"error: {err}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None


if __name__ == "__main__":
    run_recipe(main)
