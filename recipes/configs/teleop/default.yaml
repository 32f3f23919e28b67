# @package _global_
# Every key and its default: semi_torchrl/pipeline/config.py, or --help.
defaults:
  - /schema/teleop@_global_
  - _self_
