"""The units of ``benchmarks/table2.py`` as functions a Ray worker can run.

Why in the package rather than in the script: a Ray task ships its function by reference, and
every worker imports ``semi_torchrl``, not ``benchmarks/``. Each unit opens its own run
directory with the main job's stage markers (``utils/stages.py``), so a unit run twice, a
retried one or one of a restarted driver, reuses what it finished, and it returns only paths,
summaries and its stages' wall times: the artefacts stay on disk, where the next unit reads
them (``distributed/graph.py``: a shared ``out_dir``).

* ``data_task``: a suite's (or a seed's) collection, VQ-VAE and encoding;
* ``run_task``: one (row, seed) main-job run on that data: policy, DAgger rounds (if any),
  evaluation, report;
* ``reference_task``: a suite's reference rows (expert, zero, stop).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from semi_torchrl.distributed import RayOptions, evaluate_rows
from semi_torchrl.envs.towns import eval_towns
from semi_torchrl.evaluation.rollout import BASELINES
from semi_torchrl.pipeline import stages as st
from semi_torchrl.pipeline.rounds import prune_round_data
from semi_torchrl.utils.stages import Stages

__all__ = ["data_task", "reference_task", "run_stages", "run_task"]

RUN_STAGES = ("collect", "vqvae", "encode", "policy", "evaluate", "report")


def run_stages(job: DictConfig, names: Sequence[str], tag: str) -> tuple[dict[str, Any], dict[str, float]]:
    """The named main-job stages of ``job.out_dir``, resumable; (their results, each stage's
    own wall time under ``<tag>/<stage>``: from its marker, so a re-run that reuses every
    stage still reports what the experiment cost)."""
    torch.set_num_threads(int(job.threads))  # this process may be a fresh Ray worker
    out = Path(job.out_dir)
    configs = st.validate(job)
    stages = Stages(out, echo=False)
    res: dict[str, Any] = {}
    timings: dict[str, float] = {}
    fns = {"collect": st.collect, "vqvae": st.train_vqvae, "encode": st.encode,
           "policy": st.train_policy, "evaluate": st.evaluate, "report": st.report}
    after_bc = dict(st.post_bc_stages(job))  # DAgger rounds, retrains, select (the presets: none)
    fns |= after_bc
    names = list(names)
    if "policy" in names:
        i = names.index("policy") + 1
        names = [*names[:i], *after_bc, *names[i:]]
    for name in names:
        if name not in configs:  # e.g. a pixel method has no VQ-VAE stages
            continue
        res[name] = stages.run(name, lambda n=name: fns[n](job, out, res), config=configs[name])
        key = f"{tag}/{name}"
        timings[key] = timings.get(key, 0.0) + stages.done(name)["wall_s"]
    return res, timings


def data_task(job: DictConfig, names: Sequence[str], tag: str, upstream: dict | None = None) -> dict[str, Any]:
    """``names`` of collect / vqvae / encode in ``job.out_dir``; ``upstream``: the result of
    the data task whose dataset this one trains on (one VQ-VAE per seed on a shared dataset).
    Returns the VQ-VAE stage's result (None without it), the dataset and the timings."""
    if upstream is not None:
        job = OmegaConf.merge(job, {"dataset_dir": upstream["dataset_dir"]})
    res, timings = run_stages(job, names, tag)
    return {"vqvae": res.get("vqvae"), "dataset_dir": res["collect"]["dataset_dir"], "timings": timings}


def run_task(run: DictConfig, label: str, tag: str, keep_round_data: bool, data: dict[str, Any]) -> dict[str, Any]:
    """One table2 run (``label``, e.g. ``clean: semi seed 0``) on ``data``'s dataset and VQ-VAE:
    its routes file, its policy's training summary and its stages' timings (under ``tag``); its
    DAgger rounds' data is deleted afterwards unless ``keep_round_data``."""
    run = OmegaConf.merge(run, {"dataset_dir": data["dataset_dir"],
                                "vqvae_checkpoint": (data["vqvae"] or {}).get("checkpoint")})
    print(f"[table2] {label}", flush=True)
    res, timings = run_stages(run, RUN_STAGES, tag)
    p = st.final_policy(run, res)  # the evaluated policy (dagger.select)
    freed = 0 if keep_round_data else prune_round_data(run.out_dir)
    if freed:
        print(f"[table2] {label}: deleted its DAgger round data ({freed / 2**30:.2f} GiB; "
              "keep_round_data=true keeps it)", flush=True)
    return {"routes_jsonl": res["evaluate"]["routes_jsonl"], "timings": timings,
            "policy": {k: p.get(k) for k in ("chosen", "last_train_loss", "undersample", "steps", "dagger", "retrain")}}


def reference_task(job: DictConfig, root: str, tag: str) -> dict[str, Any]:
    """The reference rows of a suite (every ``BASELINES`` entry, on the methods' towns and
    routes) into ``<root>/baselines.jsonl``, each a stage of ``root``; their timings."""
    torch.set_num_threads(int(job.threads))
    jsonl = Path(root) / "baselines.jsonl"
    stages = Stages(root, echo=False)
    env_options = {"bev_size": int(job.bev_size), **OmegaConf.to_container(job.eval.env_options)}
    towns = list(job.eval.towns) if job.eval.towns else eval_towns()  # the methods' towns
    timings = {}
    for name in BASELINES:
        conf = {"towns": towns, "num_routes": int(job.eval.num_routes), "max_steps": job.eval.max_steps,
                "env_options": env_options}
        row = dict(policy=None, method=name, towns=towns, num_routes=int(job.eval.num_routes),
                   max_steps=job.eval.max_steps, seeds=(0,), env_options=env_options,
                   batch=int(job.eval.batch))
        stages.run(f"baseline_{name}", lambda r=row: len(evaluate_rows(
            [r], backend=str(job.backend), ray=RayOptions.of(job.ray), jsonl_path=jsonl)),
            config=conf)
        timings[f"{tag}/eval/{name}"] = stages.done(f"baseline_{name}")["wall_s"]
    return {"routes_jsonl": str(jsonl), "timings": timings}
