"""Train one BC policy (cnn | oreo | sw | semi | dropout) on a demonstration dataset.

    python recipes/train_policy.py dataset_dir=runs/semi_bc/dataset vqvae=runs/vqvae/vqvae.pt \
        method=semi out_dir=runs/semi
    python recipes/train_policy.py --config-name paper dataset_dir=... vqvae=...   # Table 1
    python recipes/train_policy.py method=cnn dataset_dir=... out_dir=runs/cnn      # no VQ-VAE

Latent methods encode the dataset once with the frozen VQ-VAE (cached in
``<out_dir>/latents``, reused while dataset and VQ-VAE are unchanged). Trains on the
(optionally undersampled) end frames of all but the last ``data.val_fraction`` of the
episodes, reports the validation loss on the held-out ones, and writes
``<out_dir>/policy_<method>.pt`` (resumable) plus ``masked_reconstructions.png`` and
``saliency.png`` (latent methods).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch

from semi_torchrl.pipeline.config import TrainPolicyConfig
from semi_torchrl.pipeline.training import check_vqvae_path, open_dataset, require, run_train_policy
from semi_torchrl.trainers.monitor import check_logger
from semi_torchrl.utils.config import (
    ConfigError,
    check_out_dir,
    compose_config,
    run_recipe,
    to_plain,
)

CONFIGS = Path(__file__).resolve().parent / "configs"


def main(argv: Sequence[str]) -> dict | None:
    cfg = compose_config(CONFIGS, "train_policy", argv, schema=TrainPolicyConfig)
    require(cfg, "dataset_dir")
    # every fault a user can fix, before the dataset is encoded or a step trained
    open_dataset(cfg.dataset_dir)
    check_vqvae_path(str(cfg.method), cfg.vqvae)
    try:
        check_logger(str(cfg.logger))  # an unknown name, or its package (pip extra) missing
    except ValueError as err:
        raise ConfigError(f"logger={cfg.logger}: {err}") from None
    check_out_dir(cfg.out_dir)
    torch.set_num_threads(int(cfg.threads))
    result = run_train_policy(
        cfg.dataset_dir, cfg.out_dir, cfg.policy, method=str(cfg.method), n_s=int(cfg.n_s),
        seed=int(cfg.seed), vqvae_path=cfg.vqvae, val_fraction=float(cfg.data.val_fraction),
        undersample=to_plain(cfg.data.undersample), latents_dir=cfg.latents_dir,
        logger=str(cfg.logger), progress=bool(cfg.progress),
        standstill_brake=str(cfg.data.standstill_brake), pedal_horizon=cfg.data.pedal_horizon,
    )
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    run_recipe(main)
