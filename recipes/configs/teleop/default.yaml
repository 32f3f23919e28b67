# @package _global_
# python recipes/teleop.py town=central out_dir=data/teleop frames=2000 seed=0
# Every key and its default: semi_torchrl/pipeline/config.py, or --help.
defaults:
  - /schema/teleop@_global_
  - _self_
