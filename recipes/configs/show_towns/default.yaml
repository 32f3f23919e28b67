# @package _global_
# Every key and its default: semi_torchrl/pipeline/config.py, or --help.
defaults:
  - /schema/show_towns@_global_
  - _self_
