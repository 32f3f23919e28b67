# @package _global_
# The paper's dataset size: ~100k frames in the training town (§4.2).
defaults:
  - default
  - _self_

out_dir: data/central_100k
frames: 100000
