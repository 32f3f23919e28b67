# @package _global_
# Paper scale (Table 1 gives D and K; it gives no VQ-VAE learning rate or step count).
defaults:
  - default
  - _self_

vqvae:
  model:
    num_codes: 128  # Table 1's K (the recipes' default is 256: benchmarks/results/evidence_codes.md)
  train:
    steps: 50000
    lr: 2.0e-4
    ckpt_every: 1000
    val_every: 2000
