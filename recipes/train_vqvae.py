"""Train the VQ-VAE (paper §3.1, Eq. 1) on a demonstration dataset.

    python recipes/train_vqvae.py dataset_dir=runs/semi_bc/dataset out_dir=runs/vqvae
    python recipes/train_vqvae.py --config-name paper dataset_dir=... vqvae.train.steps=20000

Trains on all but the last ``val_fraction`` of the episodes, logs held-out reconstruction
loss / perplexity / code usage, and writes ``<out_dir>/vqvae.pt`` (resumable: re-run the
same command), ``<out_dir>/reconstructions.png`` (held-out inputs vs reconstructions) and
``<out_dir>/metrics.json``: the held-out pixel recall per BEV class (``recall``), how specific
the codes are to vehicles and how often a semantic mask hides a vehicle (``semantics``), and
the class weights of the loss.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch

from semi_torchrl.pipeline.config import TrainVQVAEConfig
from semi_torchrl.pipeline.training import (
    open_dataset,
    require,
    run_train_vqvae,
    vqvae_train_config,
)
from semi_torchrl.trainers.monitor import check_logger
from semi_torchrl.utils.config import ConfigError, check_out_dir, compose_config, run_recipe

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "train_vqvae", argv, schema=TrainVQVAEConfig)
    require(cfg, "dataset_dir")
    open_dataset(cfg.dataset_dir)  # a missing or empty dataset: one line before anything is written
    try:
        check_logger(str(cfg.logger))  # an unknown name, or its package (pip extra) missing
    except ValueError as err:
        raise ConfigError(f"logger={cfg.logger}: {err}") from None
    train_cfg = vqvae_train_config(cfg.vqvae, int(cfg.seed))
    check_out_dir(cfg.out_dir)
    torch.set_num_threads(int(cfg.threads))
    result = run_train_vqvae(cfg.dataset_dir, cfg.out_dir, train_cfg,
                             val_fraction=float(cfg.val_fraction), logger=str(cfg.logger),
                             progress=bool(cfg.progress))
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    run_recipe(main)
