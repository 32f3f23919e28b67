# @package _global_
# python recipes/show_towns.py out_dir=docs/images [towns=[village]] [maps=false]
# Every key and its default: semi_torchrl/pipeline/config.py, or --help.
defaults:
  - /schema/show_towns@_global_
  - _self_
