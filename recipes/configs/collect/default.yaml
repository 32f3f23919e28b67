# @package _global_
# python recipes/collect.py [--config-name smoke|paper] [key=value ...]
# Expert demonstrations in the training town (paper §4.2). Rerun the same command to resume.
# Every key and its default: semi_torchrl/pipeline/config.py (CollectConfig), or --help.
defaults:
  - /schema/collect@_global_
  - _self_
