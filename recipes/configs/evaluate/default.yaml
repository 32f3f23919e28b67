# @package _global_
# python recipes/evaluate.py checkpoints=[a.pt,b.pt] vqvae=vqvae.pt towns=[central,village] out_dir=runs/eval
# Every key and its default: semi_torchrl/pipeline/config.py (EvaluateConfig), or --help.
defaults:
  - /schema/evaluate@_global_
  - _self_
