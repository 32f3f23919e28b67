# @package _global_
# python recipes/train_vqvae.py dataset_dir=DIR out_dir=DIR [--config-name paper] [key=value ...]
# Every key and its default: semi_torchrl/pipeline/config.py (TrainVQVAEConfig), or --help.
defaults:
  - /schema/train_vqvae@_global_
  - _self_
