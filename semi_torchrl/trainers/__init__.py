"""Training loops (paper Algorithm 1): the VQ-VAE (Eq. 1) and the BC policies (Eq. 2).

Checkpoints (``checkpoint``), monitoring (``monitor``) and the latent cache (``latents``)
live beside them. Layer: above ``data``, ``modules``, ``objectives`` and ``methods``.
"""

from semi_torchrl.trainers.bc import (
           PolicyTrainConfig,
           load_policy,
           make_mask_transform,
           train_policy,
)
from semi_torchrl.trainers.vqvae import VQTrainConfig, load_vqvae, train_vqvae

__all__ = ["PolicyTrainConfig", "VQTrainConfig", "load_policy", "load_vqvae", "make_mask_transform",
           "train_policy", "train_vqvae"]
