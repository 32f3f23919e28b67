"""Evaluate policy checkpoints (plus the expert / zero / stop reference rows) → Table 2.

    python recipes/evaluate.py checkpoints=[runs/semi/policy_semi.pt,runs/cnn/policy_cnn.pt] \
        vqvae=runs/vqvae/vqvae.pt towns=[central,village] num_routes=10 expert=true \
        zero=true stop=true out_dir=runs/eval
    python recipes/evaluate.py expert=true zero=true stop=true towns=[village] out_dir=runs/eval_rows
    python recipes/evaluate.py ... num_routes=50 first_route=50   # routes 50-99 of each town
    python recipes/evaluate.py --help          # every key, its default and meaning

Writes into ``out_dir``: ``routes.jsonl`` (one line per finished route; a re-run resumes),
``report.md`` / ``results.json`` (``write_report``), with ``plots=true`` the ``<metric>.png`` bar
charts, and ``videos/<label>_<town>.gif`` / ``.mp4`` (``video_formats``; route ``first_route`` of the first
checkpoint, or of the first row). ``first_route`` picks the routes: ``first_route .. first_route + num_routes - 1`` of each
town (``backend=local`` only past 0).
Route completion and the driving score need the expert's distances on the same routes:
without ``expert=true`` the report leaves them out and says so.
Each policy checkpoint carries its method, policy config and training seed, and
``load_policy`` gives its *best* weights (lowest held-out validation loss). The VQ-VAE is a
separate checkpoint (``train_vqvae``'s ``vqvae.pt``), passed as ``vqvae=``, except for a
method that fine-tunes its encoder (``oreo``): its checkpoint holds the fine-tuned VQ-VAE,
which is used (a ``vqvae=`` given for it is ignored, with a printed note). Checkpoints of
one method with different training seeds pool into one row (the seed dimension of the CIs).
``device=cuda`` runs the encoder and the policy on a GPU, the simulator staying on the CPU
(docs/scaling.md).
Keys and defaults: ``EvaluateConfig`` in ``semi_torchrl/pipeline/config.py``; presets
``configs/evaluate/``. Nothing changes directory or writes an output folder: relative paths
are the cwd's.

With ``parallel=true`` the worker pool's forkserver starts on this script's first lines, so it
imports the libraries while this process does (``start_forkserver_early``). With the
environment variable ``SEMI_TORCHRL_EVAL_TIMINGS=<file>`` the run also writes when each of its
phases ended (imports, config, rows, rollout, report...) to that JSON file
(``benchmarks/bench_eval_e2e.py`` reads it); the outputs are the same either way.
"""

from __future__ import annotations

import gc
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# When each phase of this run ended (``time.time()``), written out where TIMINGS_ENV names a file
STAMPS: dict[str, float] = {"start": time.time()}
TIMINGS_ENV = "SEMI_TORCHRL_EVAL_TIMINGS"
# workers.py's _PRELOAD and _ONE_THREAD_ENV (tests/test_bench_eval_e2e.py checks they agree):
# importing that module here would cost the very imports the early start overlaps
FORKSERVER_PRELOAD = ["semi_torchrl.evaluation.evaluate", "semi_torchrl.evaluation._freeze"]
ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
_TRUE = ("true", "yes", "1", "on")


def _last_override(argv: Sequence[str], key: str) -> str | None:
    """The value of the last ``key=value`` (or ``+key=`` / ``++key=``) on the command line."""
    value = None
    for arg in argv:
        k, eq, v = arg.lstrip("+").partition("=")
        if eq and k == key:
            value = v.strip().strip("'\"").lower()
    return value


def wants_worker_pool(argv: Sequence[str]) -> bool:
    """Whether the command line asks for local worker processes (``parallel=true``, more than
    one worker, ``backend`` local), read off argv before the config is composed: composing it
    needs the heavy imports the early start overlaps. A miss only loses that overlap."""
    if _last_override(argv, "parallel") not in _TRUE or _last_override(argv, "backend") not in (None, "local"):
        return False
    workers = _last_override(argv, "num_workers")
    return workers is None or (workers.isdigit() and int(workers) > 1)  # the schema's default is 2


def start_forkserver_early(argv: Sequence[str]) -> bool:
    """Start the worker pool's forkserver now, before this process imports torch and the rest.

    Why: the forkserver imports torch, torchrl, highway-env and this package once before it
    forks a worker (``evaluation.workers``), and it used to start at the first shard, after this
    process had done the same imports and planned the routes: 4-5 s of start-up between the
    two on the 2-core machine (bench_eval_e2e's "startup"; 0.2-0.3 s now). On two cores the
    two import phases now run side by side instead of one after the other. It is the server ``workers.run_shards`` would start, with
    the same preload and one-thread environment, so the workers and their results are the
    same; a server started for nothing exits with this process. Returns whether it started one.
    """
    import multiprocessing as mp

    if not wants_worker_pool(argv) or "forkserver" not in mp.get_all_start_methods():
        return False
    from multiprocessing import forkserver

    mp.get_context("forkserver").set_forkserver_preload(list(FORKSERVER_PRELOAD))
    old = {k: os.environ.get(k) for k in ONE_THREAD_ENV}
    os.environ.update(ONE_THREAD_ENV)
    try:
        forkserver.ensure_running()  # returns at once: the server imports on its own core
    except OSError:  # no server now: the pool starts one itself, or reports why it cannot
        return False
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return True


if __name__ == "__main__" and start_forkserver_early(sys.argv[1:]):
    STAMPS["forkserver_started"] = time.time()

import torch  # noqa: E402
from omegaconf import DictConfig, ListConfig, OmegaConf  # noqa: E402

from semi_torchrl.distributed import RayOptions, evaluate_rows  # noqa: E402
from semi_torchrl.envs.towns import eval_route_seeds, eval_towns  # noqa: E402
from semi_torchrl.evaluation import evaluate as _evaluate  # noqa: E402
from semi_torchrl.evaluation.report import write_report  # noqa: E402
from semi_torchrl.evaluation.rollout import BASELINES, reference_results  # noqa: E402
from semi_torchrl.evaluation.video import record_videos  # noqa: E402
from semi_torchrl.evaluation.video_files import check_video_formats  # noqa: E402
from semi_torchrl.methods import get_method  # noqa: E402
from semi_torchrl.pipeline.config import EvaluateConfig  # noqa: E402
from semi_torchrl.pipeline.stages import check_first_route  # noqa: E402
from semi_torchrl.pipeline.training import check_vqvae_path  # noqa: E402
from semi_torchrl.trainers import load_policy, load_policy_vqvae, load_vqvae  # noqa: E402
from semi_torchrl.trainers.checkpoint import load_checkpoint  # noqa: E402
from semi_torchrl.utils.config import (  # noqa: E402
    ConfigError,
    check_out_dir,
    compose_config,
    require_file,
    run_recipe,
)
from semi_torchrl.utils.device import check_device  # noqa: E402

STAMPS["imports"] = time.time()
CONFIGS = Path(__file__).resolve().parent / "configs"


def write_timings(path: str | os.PathLike) -> None:
    """``STAMPS`` and the drive's own (``evaluate.TIMINGS``) as JSON: the phase boundaries
    ``benchmarks/bench_eval_e2e.py`` reads (docs in that file)."""
    stamps = {**STAMPS, **_evaluate.TIMINGS}
    Path(path).write_text(json.dumps(dict(sorted(stamps.items(), key=lambda kv: kv[1])), indent=1) + "\n",
                          encoding="utf-8")


@dataclass
class Row:
    """One policy to evaluate: its row label, method, module, VQ-VAE, training seed, BEV size."""

    label: str
    method: str
    policy: Any
    vqvae: Any
    seed: int
    bev_size: int | None


def _as_list(x: Any) -> list:
    if x is None:
        return []
    if isinstance(x, (list, tuple, ListConfig)):
        return list(x)
    return [x]


def _bev_size(policy: Any, method: str, vqvae: Any) -> int | None:
    """The BEV size the policy was trained on, read off its input layer."""
    net = getattr(policy, "module", policy)
    if not get_method(method).needs_vqvae:
        return int(net.image_size[0])
    return int(net.in_shape[-1]) * int(vqvae.downsample)


def load_rows(cfg: DictConfig) -> list[Row]:
    """Policy rows from the checkpoints (method, seed and config from each file)."""
    ckpts = [str(c) for c in _as_list(cfg.checkpoints)]
    labels = _as_list(cfg.labels)
    vq_paths = _as_list(cfg.vqvae)
    if labels and len(labels) != len(ckpts):
        raise ConfigError(f"labels has {len(labels)} entries for {len(ckpts)} checkpoints")
    if taken := sorted(set(map(str, labels)) & set(BASELINES)):
        raise ConfigError(f"labels {taken} are reference rows' names: choose other labels")
    if len(vq_paths) > 1 and len(vq_paths) != len(ckpts):
        raise ConfigError(f"vqvae lists {len(vq_paths)} paths for {len(ckpts)} checkpoints")
    cache: dict[str, Any] = {}
    rows: list[Row] = []
    for path in ckpts:
        require_file("checkpoints", path)
    for path in vq_paths:
        require_file("vqvae", path)
    for k, path in enumerate(ckpts):
        meta = load_checkpoint(path, "policy")["config"]  # verified: damage is one line
        method, seed = meta["method"], int(meta["seed"])
        policy = load_policy(path)
        vq = load_policy_vqvae(path)  # a fine-tuning method's own encoder wins over vqvae=
        if vq is not None:
            if vq_paths:
                print(f"[evaluate] note: {path} holds its fine-tuned VQ-VAE ({method!r} trains "
                      "the encoder with the policy); using it, not the vqvae= given", flush=True)
        elif get_method(method).needs_vqvae:
            if not vq_paths:
                check_vqvae_path(method, None, where=f"checkpoints={path}: ")
            vp = str(vq_paths[k] if len(vq_paths) > 1 else vq_paths[0])
            vq = cache.setdefault(vp, load_vqvae(vp))
        label = str(labels[k]) if labels else method
        bev = _bev_size(policy, method, vq)
        if cfg.bev_size is not None and int(cfg.bev_size) != bev:  # it would crash at the first route
            raise ConfigError(f"bev_size={cfg.bev_size} but checkpoints={path} was trained on {bev}-px frames: "
                              f"set bev_size={bev} or leave it out")
        rows.append(Row(label, method, policy, vq, seed, bev))
    seen: dict[tuple[str, int], str] = {}
    for r, path in zip(rows, ckpts, strict=True):
        if (r.label, r.seed) in seen:
            raise ConfigError(f"{path} and {seen[r.label, r.seed]} are both {r.label!r} with training "
                             f"seed {r.seed}: give them different labels=[...]")
        seen[r.label, r.seed] = path
    rows += [Row(name, name, None, None, 0, cfg.bev_size) for name in BASELINES if cfg[name]]
    if not rows:
        flags = " / ".join(f"{name}=true" for name in BASELINES)
        raise ConfigError(f"nothing to evaluate: give checkpoints=[...] and/or {flags}")
    return rows


def _env_options(cfg: DictConfig, row: Row) -> dict:
    opts = {"confounded": bool(cfg.confounded), "density": float(cfg.density),
            **OmegaConf.to_container(cfg.env_options, resolve=True)}
    if row.bev_size is not None:
        opts["bev_size"] = int(row.bev_size)
    return opts


def run(cfg: DictConfig) -> dict[str, Path]:
    """Evaluate every row, write the report and videos; returns ``write_report``'s paths."""
    torch.set_num_threads(int(cfg.threads))
    try:
        check_device(str(cfg.device))
    except ValueError as err:
        raise ConfigError(str(err)) from None
    out = Path(cfg.out_dir)
    towns = [str(t) for t in _as_list(cfg.towns)] or eval_towns()
    first = check_first_route(cfg.first_route, cfg.num_routes, str(cfg.backend))
    try:
        formats = check_video_formats(list(cfg.video_formats)) if cfg.video else ()
    except ValueError as err:  # an unknown format, or mp4 without the [video] extra
        raise ConfigError(f"video_formats: {err}") from None
    rows = load_rows(cfg)
    check_out_dir(out)
    STAMPS["rows"] = time.time()
    jsonl = out / "routes.jsonl"
    jobs = []
    for row in rows:
        print(f"[evaluate] {row.label} (method {row.method}, seed {row.seed}) on {towns}", flush=True)
        jobs.append(dict(
            policy=row.policy, method=row.method, towns=towns, num_routes=int(cfg.num_routes),
            first_route=first, max_steps=cfg.max_steps, vqvae=row.vqvae, seeds=(row.seed,), label=row.label,
            env_options=_env_options(cfg, row), parallel=bool(cfg.parallel),
            num_workers=int(cfg.num_workers), batch=int(cfg.batch), batch_invariant=bool(cfg.batch_invariant),
            device=str(cfg.device),
        ))
    try:
        results = evaluate_rows(jobs, backend=str(cfg.backend), ray=RayOptions.of(cfg.ray),
                                jsonl_path=jsonl, retry_failed=bool(cfg.retry_failed))
    except ImportError as err:  # backend=ray without the extra
        raise ConfigError(str(err)) from None
    STAMPS["rollout"] = time.time()
    failed = [r for r in results if r.failed]
    notes = (
        f"checkpoints: {list(_as_list(cfg.checkpoints))}; vqvae: {cfg.vqvae}; towns: {towns}; "
        f"num_routes: {cfg.num_routes}; first_route: {first}; max_steps: {cfg.max_steps or 'town default'}; "
        f"confounded: {cfg.confounded}; density: {cfg.density}; failed routes: {len(failed)}"
    )
    paths = write_report(results, out, title=str(cfg.title), notes=notes,
                         reference=reference_results(results), plots=bool(cfg.plots))
    STAMPS["report"] = time.time()
    if cfg.video:
        row = rows[0]
        vmax = cfg.video_max_steps if cfg.video_max_steps is not None else cfg.max_steps
        for town in towns:
            dest = out / "videos" / f"{row.label}_{town}"
            try:
                record_videos(row.policy, town, eval_route_seeds(town, first + 1)[first], dest, method=row.method,
                              formats=formats, vqvae=row.vqvae, max_steps=vmax, env_options=_env_options(cfg, row))
            except Exception as err:  # noqa: BLE001  (a video is a diagnostic, not a result)
                print(f"[evaluate] no video for {town}: {type(err).__name__}: {err}", flush=True)
        STAMPS["video"] = time.time()
    print(paths["markdown"].read_text(encoding="utf-8"))
    for r in failed:
        print(f"[evaluate] FAILED {r.method} {r.town} route {r.route} seed {r.seed}: {r.reason}")
    STAMPS["end"] = time.time()
    if os.environ.get(TIMINGS_ENV):
        write_timings(os.environ[TIMINGS_ENV])
    return paths


def main(argv: Sequence[str]) -> dict[str, Path] | None:
    cfg = compose_config(CONFIGS, "evaluate", argv, schema=EvaluateConfig)
    STAMPS["config"] = time.time()
    return run(cfg)


if __name__ == "__main__":
    run_recipe(main)
    # Nothing is left to run: keep the objects torch, tensordict and torchrl built at import
    # out of the garbage collections of the interpreter's exit. Why: those passes took 1.6-2 s
    # of every run's wall time on the 2-core machine (0.2-0.3 s with this; bench_eval_e2e's
    # "exit"). The outputs are closed and synced already; atexit handlers still run.
    gc.freeze()
