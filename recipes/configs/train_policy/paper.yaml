# @package _global_
# Table 1 literally: lr 1e-7, batch 32, 4 masks, mask prob 0.6 (n_s 4, D 16, K 128 elsewhere).
defaults:
  - default
  - _self_

policy:
  train:
    steps: 100000
    lr: 1.0e-7
    ckpt_every: 2000
    val_every: 2000
