"""table2's schema, the SEMI ablation rows and the registry of every recipe's schema.

Why apart from ``pipeline/config.py``: table2 nests a whole main-job config (``job``) and adds
its own keys, so it sits on top of the recipes' schemas; the registry names them all. Both stay
importable from ``semi_torchrl.pipeline.config``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from semi_torchrl.pipeline.config import (
    CollectConfig,
    EvaluateConfig,
    SemiBCConfig,
    ShowTownsConfig,
    SummarizeConfig,
    TeleopConfig,
    TrainPolicyConfig,
    TrainVQVAEConfig,
)
from semi_torchrl.pipeline.ranges import RANGES

__all__ = ["ABLATION_ROWS", "ExportConfig", "Table2Config", "Table2RaySection", "SCHEMAS", "register_configs"]


# The SEMI ablations: which of SEMI's choices carries its gain (Table 1's values: the semi row).
ABLATION_ROWS: dict[str, dict] = {
    "semi_p03": {"policy": {"train": {"mask_prob": 0.3}}},
    "semi_p08": {"policy": {"train": {"mask_prob": 0.8}}},
    "semi_masks1": {"policy": {"train": {"num_masks": 1}}},
    "semi_per_frame": {"policy": {"train": {"mask_reference": "per_frame"}}},
    "semi_no_speed": {"policy": {"net": {"use_speed": False}}},
}


@dataclass
class Table2RaySection:
    """table2's ``ray:`` (``backend=ray``): where its task graph runs and what a task asks for
    (``semi_torchrl.distributed.graph``)."""

    address: str | None = None  # null: $RAY_ADDRESS, else a `ray start` instance here, else a new one
    num_cpus_per_task: float | None = None  # null: job.threads (a task trains with that many threads)
    num_gpus_per_task: float | None = None  # null: 1 where job.vqvae/policy.train.device or job.eval.device is cuda, else 0
    max_retries: int = 2  # re-runs of a task whose worker died; a task's own error is not retried
    start_timeout_s: float = 900.0  # no task started or finished for this long, none running: an error
    poll_s: float = 10.0  # the driver's wait timeout between progress and liveness checks


@dataclass
class Table2Config:
    """benchmarks/table2.py: every method x seed on the clean and confounded suites."""

    out_dir: str = "runs/table2"  # one main-job run directory per (suite, method, seed)
    suites: list[str] = field(default_factory=lambda: ["clean", "confounded"])
    methods: list[str] | None = None  # null: every registered method
    # per-suite methods, overriding `methods` for that suite (e.g. {confounded: [sw, semi]})
    suite_methods: dict[str, list[str] | None] = field(default_factory=dict)
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    results: str = "benchmarks/results"  # where table2_<preset>.md/.json go
    # the results files' name; null: table2_<preset>. A run that would drop rows or seeds those
    # files hold (part of a preset) is refused unless results_overwrite: give it its own stem
    results_stem: str | None = None
    results_overwrite: bool = False
    preset: str = "reduced"  # the name in the results files (set by each preset)
    plugins: list[str] = field(default_factory=list)  # modules to import first: their towns and methods (docs/extending.md)
    # local: every task in turn in this process; ray: every data, training and evaluation task
    # a Ray task, started as soon as its inputs exist (pip install -e .[ray]; docs/scaling.md)
    backend: str = "local"
    ray: Table2RaySection = field(default_factory=Table2RaySection)
    job: SemiBCConfig = field(default_factory=SemiBCConfig)  # every run's main-job settings
    # so the encoder is part of each seed's variance; false: one per suite (cheaper)
    vqvae_per_seed: bool = False  # one VQ-VAE per seed (trained with that seed, shared by its methods)
    # each seed its own collection (collect.seed + seed), dataset and VQ-VAE, so the data's
    # variance is in the intervals (implies vqvae_per_seed)
    data_per_seed: bool = False
    # SEMI ablations: the rows of ablation_rows to run; each runs every seed on
    # ablation_suites and table2_<preset>_ablations.* pairs it with the semi row on the same tests
    ablations: list[str] = field(default_factory=list)
    # row name -> main-job overrides of a SEMI run (add one: +ablation_rows.<name>.policy...=...)
    ablation_rows: dict[str, Any] = field(default_factory=lambda: {k: dict(v) for k, v in ABLATION_ROWS.items()})
    ablation_suites: list[str] = field(default_factory=lambda: ["clean"])
    # keep each finished run's DAgger round datasets and latents (~1 GB per reduced_dagger run);
    # false deletes them after the run's report (rounds.prune_round_data); a re-run still reuses all
    keep_round_data: bool = False
    # print the task graph, each task's measured or estimated time and the wall time on each
    # dry_run_workers count, and run nothing (pipeline/cost_model.py); dry_run_out: also write
    # that .md and the .json beside it (null: print only)
    dry_run: bool = False
    dry_run_workers: list[int] = field(default_factory=lambda: [1, 8, 32])
    dry_run_out: str | None = None


Table2Config.RANGES = RANGES  # as every recipe's schema (pipeline/config.py)


@dataclass
class ExportConfig:
    """recipes/export.py: a dataset to a Minari dataset (direction=export), or back (import)."""

    direction: str = "export"  # export: dataset_dir -> Minari dataset_id; import: dataset_id -> out_dir
    dataset_id: str = "???"  # required: the Minari id, (namespace/)name-v<version>; import: or a Minari dataset folder
    dataset_dir: str | None = None  # export: the dataset to export (dataset.json + storage/)
    out_dir: str | None = None  # import: the dataset directory to write (train on it with dataset_dir=)
    root: str | None = None  # the Minari datasets folder; null: $MINARI_DATASETS_PATH, else ~/.minari/datasets
    overwrite: bool = False  # replace an existing Minari dataset id (export) or out_dir (import)
    author: str | None = None  # export: the Minari metadata's author
    author_email: str | None = None  # export: the Minari metadata's author_email
    code_permalink: str | None = None  # export: the Minari metadata's code_permalink
    description: str | None = None  # export: added to the generated description
    verify: str = "cheap"  # export: check the dataset's files first: cheap, full or none


ExportConfig.RANGES = RANGES

SCHEMAS: dict[str, type] = {
    "semi_bc": SemiBCConfig, "collect": CollectConfig, "train_vqvae": TrainVQVAEConfig,
    "train_policy": TrainPolicyConfig, "evaluate": EvaluateConfig, "summarize": SummarizeConfig,
    "show_towns": ShowTownsConfig, "teleop": TeleopConfig, "table2": Table2Config,
    "export": ExportConfig,
}


def register_configs() -> None:
    """Store every schema as ``schema/<recipe>`` in hydra's ConfigStore (idempotent)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, node in SCHEMAS.items():
        cs.store(group="schema", name=name, node=node)
