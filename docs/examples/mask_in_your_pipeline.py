"""SEMI's semantic mask in your own TorchRL replay-buffer pipeline.

Why this shape: SEMI's mask is a TorchRL ``Transform`` over VQ codes, so it plugs into any
``ReplayBuffer`` as a sampling-time augmentation, beside your own storage and sampler. Here:
BEV frames from a town, encoded by a VQ-VAE (``VQEncode``), stored as sequences of n_s frames in
a ``LazyTensorStorage``; every sample comes out with ``num_masks`` masked copies, each hiding
whole codebook entries (objects) chosen from the sequence's first frame (paper §3.2).

    python docs/examples/mask_in_your_pipeline.py

An untrained VQ-VAE keeps this fast; use ``semi_torchrl.load_vqvae("runs/semi_bc/vqvae/vqvae.pt")``
for a trained one.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from semi_torchrl import VQVAE, SemanticMaskTransform, VQEncode, VQVAEConfig, make_env, make_expert


def main(n_s: int = 4, frames: int = 24) -> TensorDict:
    torch.manual_seed(0)
    env = make_env("central", seed=0, bev_size=64, expert=True)  # a TorchRL env (seed 0: not an eval route)
    rollout = env.rollout(frames, make_expert(env))  # the privileged expert drives
    vqvae = VQVAE(VQVAEConfig(hidden_channels=16, num_res_blocks=1)).eval()
    encoded = VQEncode(vqvae)(rollout.select("pixels").clone())  # + latent [D, h, w], codes [h, w]

    # sequences of n_s consecutive frames: [N, n_s, ...]
    starts = torch.arange(frames - n_s + 1)
    idx = starts[:, None] + torch.arange(n_s)
    seqs = TensorDict({"latent": encoded["latent"][idx], "codes": encoded["codes"][idx],
                       "action": rollout["action"][idx[:, -1]]}, batch_size=[len(starts)])

    mask = SemanticMaskTransform(vqvae.cfg.num_codes, mask_prob=0.6, num_masks=4, generator=0)
    rb = ReplayBuffer(storage=LazyTensorStorage(len(seqs)), batch_size=8, transform=mask)
    rb.extend(seqs)
    batch = rb.sample()  # [8, 4]: every sample, 4 masked copies
    hidden = (batch["masked_latent"] == 0).all(dim=-3).float().mean()  # cells zeroed in all D
    print(f"sampled {tuple(batch.batch_size)}; masked_latent {tuple(batch['masked_latent'].shape)}; "
          f"{hidden:.0%} of the cells hidden at mask_prob 0.6")
    return batch


if __name__ == "__main__":
    main()
