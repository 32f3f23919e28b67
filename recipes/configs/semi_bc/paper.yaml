# @package _global_
# Paper scale: 100k frames, Table 1 hyper-parameters (lr 1e-7 literally), 10 routes per town,
# 2500-frame cap. Table 1 gives D and K of the VQ-VAE but no learning rate or step count.
defaults:
  - default
  - _self_

out_dir: runs/semi_bc_paper
collect:
  frames: 100000
vqvae:
  model:
    num_codes: 128  # Table 1's K (the recipes' default is 256: benchmarks/results/evidence_codes.md)
  train:
    steps: 50000
    lr: 2.0e-4
    ckpt_every: 1000
    val_every: 2000
dagger:
  rounds: 0  # the paper's method is behaviour cloning alone
policy:
  net:  # the paper's feature compressor: an MLP
    conv: []
    compressor: [512, 256]
  train:
    steps: 100000
    lr: 1.0e-7          # Table 1; with Adam it barely moves the weights (DESIGN.md, "lr")
    mask_prob: 0.6      # Table 1 (the recipes' default is 0.3: benchmarks/results/evidence_mask_prob.md)
    ckpt_every: 2000
    val_every: 2000
eval:
  num_routes: 10
  max_steps: 2500
report:
  video_max_steps: 500  # a 2500-frame GIF per town would hold ~0.5 GB of frames in memory
