# @package _global_
# The main job: python recipes/semi_bc.py [--config-name smoke|paper] [key=value ...]
# Every key and its default: semi_torchrl/pipeline/config.py (SemiBCConfig), or --help.
# Stages: collect -> vqvae -> encode -> policy -> evaluate -> report (each reused when finished).
defaults:
  - /schema/semi_bc@_global_
  - _self_
