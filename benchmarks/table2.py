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
refused.

    python benchmarks/table2.py                          # the reduced preset (about 66 min at 139 raw steps/s)
    python benchmarks/table2.py suites=[clean]           # its clean suite only
    python benchmarks/table2.py suite_methods.confounded=[cnn,oreo,sw,semi,dropout]  # all five there too
    python benchmarks/table2.py --config-name quick      # ~12 min, a first look
    python benchmarks/table2.py --config-name full       # paper scale (hours)
    python benchmarks/table2.py --config-name full dry_run=true  # its task graph and cost; runs nothing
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
from omegaconf import DictConfig, OmegaConf, open_dict  # noqa: E402
from table2_stats import write_stats  # noqa: E402  (sibling script: the paired statistics)

from semi_torchrl.distributed import RayOptions, evaluate_rows  # noqa: E402
from semi_torchrl.envs.towns import eval_towns  # noqa: E402
from semi_torchrl.evaluation.metrics import aggregate_all  # noqa: E402
from semi_torchrl.evaluation.report import load_results, report_markdown, write_report  # noqa: E402
from semi_torchrl.evaluation.rollout import BASELINES, reference_results  # noqa: E402
from semi_torchrl.methods import METHODS, get_method  # noqa: E402
from semi_torchrl.pipeline import stages as st  # noqa: E402
from semi_torchrl.pipeline.cost_model import dry_run  # noqa: E402
from semi_torchrl.pipeline.recipe_configs import Table2Config  # noqa: E402
from semi_torchrl.pipeline.rounds import prune_round_data  # noqa: E402
from semi_torchrl.utils.config import ConfigError, compose_config, run_recipe  # noqa: E402
from semi_torchrl.utils.io import atomic_write, write_json_atomic  # noqa: E402
from semi_torchrl.utils.results import machine  # noqa: E402
from semi_torchrl.utils.stages import Stages  # noqa: E402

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


def _run(job: DictConfig, names: Sequence[str], timings: dict[str, float], tag: str) -> dict:
    """The named main-job stages of ``job.out_dir``, resumable, timed under ``tag``."""
    out = Path(job.out_dir)
    configs = st.validate(job)
    stages = Stages(out, echo=False)
    res: dict[str, Any] = {}
    fns = {"collect": st.collect, "vqvae": st.train_vqvae, "encode": st.encode,
           "policy": st.train_policy, "evaluate": st.evaluate, "report": st.report}
    after_bc = dict(st.post_bc_stages(job))  # DAgger rounds, retrains, select (the presets: none)
    fns |= after_bc
    if "policy" in names:
        i = names.index("policy") + 1
        names = [*names[:i], *after_bc, *names[i:]]
    for name in names:
        if name not in configs:  # e.g. a pixel method has no VQ-VAE stages
            continue
        res[name] = stages.run(name, lambda n=name: fns[n](job, out, res), config=configs[name])
        # the stage's own wall time when it ran (its marker), so a re-run that reuses every
        # stage still reports what the experiment cost
        timings[f"{tag}/{name}"] = timings.get(f"{tag}/{name}", 0.0) + stages.done(name)["wall_s"]
    return res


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


def run_suite(cfg: DictConfig, suite: str, root: Path, timings: dict[str, float]) -> tuple:
    """One suite end to end; returns (method rows' + baselines' results, training summaries,
    ablation rows' results)."""
    job = _suite_job(cfg, suite, root)
    job.method = "semi"  # any latent method: the shared stages do not depend on it
    per_data = bool(cfg.data_per_seed)
    per_seed = per_data or bool(cfg.vqvae_per_seed)
    shared = {} if per_data else _run(job, ("collect",) if per_seed else ("collect", "vqvae", "encode"),
                                      timings, f"{suite}/shared")
    vqvaes = {int(s): shared.get("vqvae") for s in cfg.seeds}
    datasets = {int(s): shared.get("collect", {}).get("dataset_dir") for s in cfg.seeds}
    if per_seed:  # seed s's VQ-VAE, trained with seed s on the suite's (or seed s's own) dataset
        for s in cfg.seeds:
            over = ({"out_dir": str(root / f"data_s{s}"), "collect": {"seed": data_seed(job, s)}}
                    if per_data else {"out_dir": str(root / f"vqvae_s{s}"), "dataset_dir": datasets[int(s)]})
            sj = OmegaConf.merge(job, {"seed": int(s)}, over)
            res = _run(sj, ("collect", "vqvae", "encode"), timings, f"{suite}/shared")
            vqvaes[int(s)], datasets[int(s)] = res["vqvae"], res["collect"]["dataset_dir"]
    results, ablated = [], []
    summaries = {"vqvae": vqvaes[int(cfg.seeds[0])].get("metrics"), "policies": {},
                 "vqvae_per_seed": {f"s{s}": v.get("metrics") for s, v in vqvaes.items()}
                 if per_seed else None}
    for name, method, over in _rows_of(cfg, suite):
        for seed in cfg.seeds:
            run = OmegaConf.merge(job, over, {
                "out_dir": str(root / f"{name}_s{seed}"), "method": method, "seed": int(seed),
                "dataset_dir": datasets[int(seed)],
                "vqvae_checkpoint": vqvaes[int(seed)]["checkpoint"],
                "eval": dict.fromkeys(BASELINES, False), "report": {"video": False}})
            print(f"[table2] {suite}: {name} seed {seed}", flush=True)
            res = _run(run, ("collect", "vqvae", "encode", "policy", "evaluate", "report"),
                       timings, f"{suite}/{name}")
            rows = load_results(res["evaluate"]["routes_jsonl"])
            if name == method:
                results += rows
            else:  # an ablation: its run is a SEMI run, its row is named after the ablation
                ablated += [dataclasses.replace(r, method=name) for r in rows]
            p = st.final_policy(run, res)  # the evaluated policy (dagger.select)
            summaries["policies"][f"{name}_s{seed}"] = {
                k: p.get(k) for k in ("chosen", "last_train_loss", "undersample", "steps", "dagger", "retrain")}
            if not cfg.keep_round_data and (freed := prune_round_data(run.out_dir)):
                print(f"[table2] {suite}: {name} seed {seed}: deleted its DAgger round data "
                      f"({freed / 2**30:.2f} GiB; keep_round_data=true keeps it)", flush=True)
    jsonl = root / "baselines.jsonl"
    stages = Stages(root, echo=False)
    env_options = {"bev_size": int(job.bev_size), **OmegaConf.to_container(job.eval.env_options)}
    towns = list(job.eval.towns) if job.eval.towns else eval_towns()  # the methods' towns
    for name in BASELINES:
        conf = {"towns": towns, "num_routes": int(job.eval.num_routes), "max_steps": job.eval.max_steps,
                "env_options": env_options}
        row = dict(policy=None, method=name, towns=towns, num_routes=int(job.eval.num_routes),
                   max_steps=job.eval.max_steps, seeds=(0,), env_options=env_options,
                   batch=int(job.eval.batch))
        stages.run(f"baseline_{name}", lambda r=row: len(evaluate_rows(
            [r], backend=str(job.backend), ray=RayOptions.of(job.ray), jsonl_path=jsonl)),
            config=conf)
        timings[f"{suite}/eval/{name}"] = stages.done(f"baseline_{name}")["wall_s"]
    results += [r for r in load_results(jsonl) if r.method in BASELINES]
    write_report(results, root / "report", title=f"Table 2 ({suite} suite)",
                 reference=reference_results(results))
    return results, summaries, ablated


def _compact(results: list) -> dict:
    """{method: {town|Total: {metric: value}}}: the paper's four survival-weighted as in the
    paper, driving score / route completion / success rate / distance plain means (completion
    against the suite's expert rows), infraction totals and per km, the driving score's sd."""
    out = {}
    for method, towns in aggregate_all(results, reference=reference_results(results)).items():
        out[method] = {t: {k: (None if v != v else v) for k, v in agg.weighted.items()} | {
            "infractions": agg.infractions, "n_tests": agg.n_tests, "n_failed": agg.n_failed}
            | {k: v for k, v in agg.to_dict().items() if k in ("infractions_per_km", "km_driven", "driving_score_std")}
            for t, agg in towns.items()}
    return out


def _training_md(suite: str, sm: dict) -> list[str]:
    """Why the rows drive as they do: the suite's VQ-VAE and each policy's chosen checkpoint."""
    md = [f"### Training summary ({suite} suite)", ""]
    per_seed = sm.get("vqvae_per_seed") or {}
    for seed, v in (per_seed.items() if per_seed else [("", sm.get("vqvae") or {})]):
        if not v:
            continue
        fmt = lambda d: ", ".join(f"{k} {x:.3f}" for k, x in (d or {}).items())  # noqa: E731
        sem = v.get("semantics") or {}
        prec = f"precision {fmt(v['precision'])}; " if v.get("precision") else ""
        md += [f"VQ-VAE{f' of seed {seed[1:]}' if seed else ''} (held-out frames): recall {fmt(v.get('recall'))}; {prec}vehicle-specific codes on {sem.get('specificity', float('nan')):.3f} "
               f"of the vehicle cells; a semantic mask hides a vehicle {sem.get('removal_semantic', float('nan')):.3f} "
               f"of the time at p = {sem.get('mask_prob')} (cell dropout {sem.get('removal_dropout', float('nan')):.3f}).", ""]
    md += ["| run | DAgger round (its policy's episodes: crashed / driven) | steps | chosen step | held-out loss | last train loss | rare : abundant before → after |",
           "|---|---|---|---|---|---|---|"]
    for name, p in sm["policies"].items():
        ch, u, dg = p.get("chosen") or {}, p.get("undersample") or {}, p.get("dagger")
        vl = ch.get("val_loss")
        rt = p.get("retrain")  # job.dagger.select_seeds: the last round retrained with another seed
        rnd = (f"{dg['round']} ({dg['policy_crashed']} / {dg['policy_episodes']})" if dg
               else f"{rt['round']}, retrained with seed {rt['seed']}" if rt else "0 (BC)")
        md.append(f"| {name} | {rnd} | {p.get('steps')} | {ch.get('step')} | {'n/a' if vl is None else f'{vl:.4f}'} | "
                  f"{p.get('last_train_loss') or float('nan'):.4f} | 1 : {u.get('abundant_per_rare_before', float('nan')):.2f}"
                  f" → 1 : {u.get('abundant_per_rare_after', float('nan')):.2f} |")
    return md + [""]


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
    timings: dict[str, float] = {}
    start = time.perf_counter()
    try:
        runs = {suite: run_suite(cfg, suite, out / suite, timings) for suite in cfg.suites}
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
    }
    res_dir = Path(cfg.results)
    summary = {"meta": meta, "suites": {s: _compact(r) for s, r in reports.items()},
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
        md += _training_md(suite, summary["training"][suite])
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
    return run(cfg)


if __name__ == "__main__":
    run_recipe(main)
