"""The main job, end to end: collect → VQ-VAE → encode → SEMI policy → evaluate → report.

    python recipes/semi_bc.py                              # default: a first run, ~20 min on 2 idle cores
    python recipes/semi_bc.py --config-name smoke out_dir=/tmp/smoke   # CI, ~1 min
    python recipes/semi_bc.py --config-name paper          # paper scale (100k frames, Table 1)
    python recipes/semi_bc.py method=sw dataset_dir=runs/semi_bc/dataset out_dir=runs/sw

Re-running the same command resumes: finished stages are reused (see ``<out_dir>/stages.jsonl``),
an interrupted one restarts (collection and training from where they stopped). The run's
layout and stage rules are in ``semi_torchrl/main_job.py``; presets in ``configs/semi_bc/``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import OmegaConf

from semi_torchrl._utils.config import compose_config, run_recipe
from semi_torchrl.pipeline.main_job import run_semi_bc

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: Sequence[str]) -> dict | None:
    cfg, print_only = compose_config(CONFIGS, "semi_bc", argv)
    if print_only:
        print(OmegaConf.to_yaml(cfg))
        return
    return run_semi_bc(cfg)


if __name__ == "__main__":
    run_recipe(main)
