"""The comparison of paper Table 2: every method × several seeds, clean and confounded suites.

For each suite (``clean``; ``confounded``: the ego's previous brake command is drawn into the
BEV as a brake light, at collection *and* evaluation, the de Haan / OREO "previous action on
screen" confounder), this script

1. collects expert demonstrations in the training town (``semi_torchrl.dataset.collect``),
2. trains one VQ-VAE on them (``pipeline.run_train_vqvae``),
3. trains every method (cnn, oreo, sw, semi, dropout) with every seed
   (``pipeline.run_train_policy``),
4. evaluates each policy, the expert (upper bound) and the zero-action policy (floor) on every
   evaluation town (``evaluation.evaluate_policy``), and
5. writes the Table-2-style report per suite (``report.write_report``) and a combined
   ``benchmarks/results/table2_<preset>.md`` + ``.json`` with the command, the machine, the wall
   time of each stage and the paper's own Table 2 beside ours.

Every stage is resumable (collection resumes, training resumes from its checkpoint, evaluation
skips the routes already in its JSONL), so an interrupted run is continued by re-running it.

    python benchmarks/table2.py                      # the reduced preset (~45 min on 2 cores)
    python benchmarks/table2.py --preset quick       # ~12 min, a first look
    python benchmarks/table2.py --preset full        # paper scale (hours)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402
import torchrl  # noqa: E402

from semi_torchrl import eval_towns  # noqa: E402
from semi_torchrl.data import collect  # noqa: E402
from semi_torchrl.evaluation.metrics import aggregate_all  # noqa: E402
from semi_torchrl.evaluation.report import load_results, report_markdown, write_report  # noqa: E402
from semi_torchrl.evaluation.rollout import evaluate_policy  # noqa: E402
from semi_torchrl.methods import METHODS  # noqa: E402
from semi_torchrl.pipeline.steps import steps as pl  # noqa: E402
from semi_torchrl.trainers import load_policy, load_vqvae  # noqa: E402

RESULTS = Path(__file__).parent / "results"

PRESETS: dict[str, dict] = {
    # ~12 minutes on 2 cores: 500 BC steps per policy; a first look, not a conclusion.
    "quick": {
        "frames": 6000, "num_workers": 2, "seeds": [0, 1, 2], "num_routes": 2, "max_steps": 100,
        "vqvae": {"model": {"num_codes": 128, "embedding_dim": 16, "hidden_channels": 32,
                            "num_res_blocks": 1, "reseed_dead_codes": True},
                  "train": {"steps": 600, "batch_size": 32, "lr": 1e-3, "ckpt_every": 200,
                            "log_every": 50, "val_every": 200, "val_size": 256}},
        "policy": {"net": {"compressor": [256, 128], "head_hidden": [64], "use_speed": True},
                   "cnn": {"channels": [16, 32, 32], "compressor": [128], "head_hidden": [64],
                           "use_speed": True},
                   "train": {"steps": 500, "batch_size": 32, "lr": 1e-4, "num_masks": 4,
                             "mask_prob": 0.6, "ckpt_every": 250, "log_every": 50,
                             "val_every": 250, "val_size": 256}},
        "undersample": {"brake_threshold": 0.1, "steer_threshold": 0.3, "abundant_per_rare": 3.0},
    },
    # Sized so that the whole comparison (2 suites × 5 methods × 3 seeds + expert + zero rows)
    # ends in about 45 minutes on a 2-core machine; the numbers are real but small-sample.
    "reduced": {
        "frames": 12000, "num_workers": 2, "seeds": [0, 1, 2], "num_routes": 3, "max_steps": 150,
        "vqvae": {"model": {"num_codes": 128, "embedding_dim": 16, "hidden_channels": 32,
                            "num_res_blocks": 1, "reseed_dead_codes": True},
                  "train": {"steps": 1000, "batch_size": 32, "lr": 1e-3, "ckpt_every": 250,
                            "log_every": 50, "val_every": 250, "val_size": 256}},
        "policy": {"net": {"compressor": [256, 128], "head_hidden": [64], "use_speed": True},
                   "cnn": {"channels": [16, 32, 32], "compressor": [128], "head_hidden": [64],
                           "use_speed": True},
                   "train": {"steps": 1500, "batch_size": 32, "lr": 1e-4, "num_masks": 4,
                             "mask_prob": 0.6, "ckpt_every": 500, "log_every": 50,
                             "val_every": 500, "val_size": 256}},
        "undersample": {"brake_threshold": 0.1, "steer_threshold": 0.3, "abundant_per_rare": 3.0},
    },
    # A code-path check (seconds to a few minutes): tiny data, nets, routes.
    "smoke": {
        "frames": 300, "num_workers": 1, "seeds": [0, 1], "num_routes": 1, "max_steps": 20, "bev_size": 32,
        "vqvae": {"model": {"hidden_channels": 16, "num_res_blocks": 1},
                  "train": {"steps": 20, "ckpt_every": 10, "log_every": 10, "val_every": 10, "val_size": 32}},
        "policy": {"net": {"compressor": [32], "head_hidden": [16]},
                   "cnn": {"channels": [8, 8], "compressor": [16], "head_hidden": [16]},
                   "train": {"steps": 10, "ckpt_every": 10, "log_every": 5, "val_every": 10, "val_size": 32}},
        "undersample": {"brake_threshold": 0.1, "steer_threshold": 0.3, "abundant_per_rare": 3.0},
    },
    # Paper scale: 100k frames, Table 1 (lr 1e-7 is kept in recipes' paper preset; here the
    # working lr), 10 routes per town, 2500-frame cap. Hours on 2 cores.
    "full": {
        "frames": 100_000, "num_workers": 2, "seeds": [0, 1, 2, 3, 4], "num_routes": 10,
        "max_steps": 2500,
        "vqvae": {"model": {"num_codes": 128, "embedding_dim": 16, "reseed_dead_codes": True},
                  "train": {"steps": 10_000, "batch_size": 32, "lr": 1e-3, "ckpt_every": 500,
                            "log_every": 100, "val_every": 1000, "val_size": 1024}},
        "policy": {"net": {"compressor": [512, 256], "head_hidden": [64], "use_speed": True},
                   "cnn": {"channels": [32, 64, 64, 64], "compressor": [256], "head_hidden": [64],
                           "use_speed": True},
                   "train": {"steps": 20_000, "batch_size": 32, "lr": 1e-4, "num_masks": 4,
                             "mask_prob": 0.6, "ckpt_every": 1000, "log_every": 100,
                             "val_every": 1000, "val_size": 2048}},
        "undersample": {"brake_threshold": 0.1, "steer_threshold": 0.3, "abundant_per_rare": 3.0},
    },
}
SUITES = {"clean": False, "confounded": True}


def _timed(log: dict, name: str, fn, *args, **kwargs):
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    log[name] = log.get(name, 0.0) + time.perf_counter() - start
    print(f"[table2] {name}: {time.perf_counter() - start:.0f} s", flush=True)
    return out


def run_suite(name: str, confounded: bool, p: dict, out: Path, methods: list[str], timings: dict) -> Path:
    """One suite end to end; returns its routes JSONL."""
    root = out / name
    env_options = {"bev_size": p.get("bev_size", 64), "confounded": confounded}
    ds_dir = root / "dataset"
    _timed(timings, f"{name}/collect", collect, ds_dir, towns=("roundabout",), frames=p["frames"],
           seed=0, num_workers=p["num_workers"], env_options=env_options, progress=False)
    vq_cfg = pl.vqvae_train_config(p["vqvae"], seed=0)
    vq = _timed(timings, f"{name}/vqvae", pl.run_train_vqvae, ds_dir, root / "vqvae", vq_cfg,
                val_fraction=0.1, logger="none", progress=False)
    vqvae = load_vqvae(vq["checkpoint"])
    jsonl = root / "routes.jsonl"
    towns = eval_towns()
    for method in methods:
        for seed in p["seeds"]:
            r = _timed(timings, f"{name}/train/{method}", pl.run_train_policy, ds_dir,
                       root / f"{method}_s{seed}", p["policy"], method=method, n_s=4, seed=seed,
                       vqvae_path=vq["checkpoint"], val_fraction=0.1, undersample=p["undersample"],
                       latents_dir=root / "latents", logger="none", progress=False)
            policy = load_policy(r["checkpoint"], method)
            _timed(timings, f"{name}/eval/{method}", evaluate_policy, policy, method=method,
                   towns=towns, num_routes=p["num_routes"], max_steps=p["max_steps"], vqvae=vqvae,
                   seeds=(seed,), env_options=env_options, jsonl_path=jsonl)
    for method in ("expert", "zero"):
        _timed(timings, f"{name}/eval/{method}", evaluate_policy, None, method=method, towns=towns,
               num_routes=p["num_routes"], max_steps=p["max_steps"], seeds=(0,),
               env_options=env_options, jsonl_path=jsonl)
    write_report(load_results(jsonl), root / "report", title=f"Table 2 ({name} suite)")
    return jsonl


def _compact(results) -> dict:
    """{method: {town|Total: {metric: value}}} survival-weighted, as in the paper."""
    out = {}
    for method, towns in aggregate_all(results).items():
        out[method] = {t: {k: (None if v != v else v) for k, v in agg.weighted.items()} | {
            "n_tests": agg.n_tests, "n_failed": agg.n_failed} for t, agg in towns.items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", choices=sorted(PRESETS), default="reduced")
    ap.add_argument("--out-dir", default="runs/table2", help="work directory (datasets, checkpoints)")
    ap.add_argument("--methods", nargs="*", default=list(METHODS))
    ap.add_argument("--suites", nargs="*", default=list(SUITES), choices=list(SUITES))
    ap.add_argument("--results", default=str(RESULTS), help="where table2.md/json go")
    args = ap.parse_args()
    torch.set_num_threads(1)
    p = PRESETS[args.preset]
    out = Path(args.out_dir) / args.preset
    timings: dict[str, float] = {}
    start = time.perf_counter()
    reports = {}
    for suite in args.suites:
        jsonl = run_suite(suite, SUITES[suite], p, out, args.methods, timings)
        reports[suite] = load_results(jsonl)
    wall = time.perf_counter() - start
    meta = {
        "command": "python " + " ".join(sys.argv), "preset": args.preset, "preset_config": p,
        "machine": f"{platform.platform()} | {platform.machine()} | {os.cpu_count()} CPUs",
        "torch": torch.__version__, "torchrl": torchrl.__version__, "wall_time_s": round(wall, 1),
        "stage_seconds": {k: round(v, 1) for k, v in timings.items()},
    }
    res_dir = Path(args.results)
    res_dir.mkdir(parents=True, exist_ok=True)
    summary = {"meta": meta, "suites": {s: _compact(r) for s, r in reports.items()}}
    stem = f"table2_{args.preset}"
    tmp = res_dir / f"{stem}.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    os.replace(tmp, res_dir / f"{stem}.json")
    md = [f"# Table 2 on highway-env ({args.preset} preset)", "",
          f"Command: `{meta['command']}`  ", f"Machine: {meta['machine']}; torch {meta['torch']}, "
          f"torchrl {meta['torchrl']}  ", f"Wall time: {wall / 60:.1f} min", "",
          f"Preset: {json.dumps({k: v for k, v in p.items() if k not in ('vqvae', 'policy')})}", ""]
    for suite, results in reports.items():
        md += [report_markdown(results, title=f"{suite} suite"), ""]
    md += ["## Stage wall times (s)", "", "| stage | s |", "|---|---|"]
    md += [f"| {k} | {v:.0f} |" for k, v in meta["stage_seconds"].items()]
    tmp = res_dir / f"{stem}.md.tmp"
    tmp.write_text("\n".join(md) + "\n")
    os.replace(tmp, res_dir / f"{stem}.md")
    print("\n".join(md))


if __name__ == "__main__":
    main()
