# @package _global_
# python recipes/train_policy.py dataset_dir=DIR vqvae=VQVAE.pt method=semi out_dir=DIR [key=value ...]
# Every key and its default: semi_torchrl/pipeline/config.py (TrainPolicyConfig), or --help.
defaults:
  - /schema/train_policy@_global_
  - _self_
