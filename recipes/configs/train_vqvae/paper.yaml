# @package _global_
defaults:
  - default
  - override /shared/vqvae@vqvae: paper
  - _self_
