"""The main job, end to end: the boxes of the paper's Fig. 2, top to bottom.

    python recipes/semi_bc.py                              # default: ~24 min on 2 idle cores (benchmarks/results/semi_bc_default/)
    python recipes/semi_bc.py --config-name smoke out_dir=runs/smoke   # CI, ~1 min
    python recipes/semi_bc.py --config-name paper          # paper scale (100k frames, Table 1)
    python recipes/semi_bc.py method=sw dataset_dir=runs/semi_bc/dataset out_dir=runs/sw
    python recipes/semi_bc.py --help                       # every key, its default and meaning

Re-running the same command resumes: finished stages are reused (see ``<out_dir>/stages.jsonl``),
an interrupted one restarts (collection and training from where they stopped); a finished
stage with other settings is refused, naming the keys. The stage functions are
``semi_torchrl/pipeline/stages.py``; the keys and defaults ``semi_torchrl/pipeline/config.py``
(``SemiBCConfig``); presets ``configs/semi_bc/``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from semi_torchrl.methods import get_method
from semi_torchrl.pipeline import stages as st
from semi_torchrl.pipeline.config import SemiBCConfig
from semi_torchrl.utils.config import check_out_dir, compose_config, run_recipe
from semi_torchrl.utils.io import atomic_write
from semi_torchrl.utils.results import machine
from semi_torchrl.utils.stages import Stages

CONFIGS = Path(__file__).resolve().parent / "configs"


def run(cfg: DictConfig) -> dict[str, Any]:
    out = Path(cfg.out_dir)
    configs = st.validate(cfg)  # every config error, before any stage runs
    check_out_dir(out)  # an unwritable out_dir: one line now, not a traceback from the first stage
    stages = Stages(out)
    for name, stage_cfg in configs.items():  # a finished stage with other settings: refuse now
        stages.check(name, stage_cfg)
    atomic_write(out / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    torch.set_num_threads(int(cfg.threads))

    def stage(name: str, fn) -> None:
        res[name] = stages.run(name, lambda: fn(cfg, out, res), config=configs[name])

    res: dict[str, Any] = {}
    # Expert demonstrations in the training town (§4.2): BEV frames, speed, the expert's action.
    stage("collect", st.collect)
    if get_method(cfg.method).needs_vqvae:
        # Green arrow: the VQ-VAE (Eq. 1); then every frame encoded once by its frozen encoder.
        stage("vqvae", st.train_vqvae)
        stage("encode", st.encode)
    # Red arrow (masks from each sequence's first frame) and blue arrow (BC policy, Eq. 2).
    stage("policy", st.train_policy)
    # DAgger (not the paper's; dagger.rounds=0 turns it off): the policy drives, the expert labels
    # the frames it visits, the next policy trains on them too; dagger.select_seeds retrains the
    # last round with other seeds; dagger.select=drive keeps whichever of BC and those drives best.
    for name, fn in st.post_bc_stages(cfg):
        stage(name, fn)
    # §5.1: every test route of every town, the expert and zero-action rows beside the policy.
    torch.set_num_threads(int(cfg.eval.threads))
    stage("evaluate", st.evaluate)
    # Table 2 layout, plots, one GIF per town.
    stage("report", st.report)

    table = stages.timing_table()
    atomic_write(out / "timings.md", f"# Stage timings ({out})\n\nMachine: {machine()}; torch threads "
                 f"{cfg.threads}\n\n{table}\n")
    print("\n" + table)
    st.print_results(res)
    return res


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "semi_bc", argv, schema=SemiBCConfig)
    return run(cfg)


if __name__ == "__main__":
    run_recipe(main)
