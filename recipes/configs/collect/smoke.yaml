# @package _global_
# Seconds: a tiny dataset to check the pipeline end to end.
defaults:
  - default
  - _self_

out_dir: outputs/collect_smoke
frames: 200
num_workers: 1
episode_len: 50
env_options:
  bev_size: 32
contact_sheet: 9
