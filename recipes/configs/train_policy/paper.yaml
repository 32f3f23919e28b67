# @package _global_
# Table 1: lr 1e-7, batch 32, 4 masks, mask prob 0.6, n_s 4 (D 16, K 128 come from the VQ-VAE).
defaults:
  - default
  - override /shared/policy@policy: paper
  - _self_
n_s: 4
