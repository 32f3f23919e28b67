# @package _global_
# Paper scale: 100k frames, Table 1 hyper-parameters, 10 routes per town, 2500-frame cap.
defaults:
  - default
  - override /shared/vqvae@vqvae: paper
  - override /shared/policy@policy: paper
  - _self_

out_dir: runs/semi_bc_paper
collect:
  frames: 100000
eval:
  num_routes: 10
  max_steps: 2500
report:
  video_max_steps: 500  # a 2500-frame GIF per town would hold ~0.5 GB of frames in memory
