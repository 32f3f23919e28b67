# @package _global_
# CI smoke run (<= 3 min on 2 cores): tiny dataset, 32x32 BEV, tiny nets, 1 short route per town.
defaults:
  - default
  - _self_

out_dir: runs/semi_bc_smoke
bev_size: 32
progress: false
collect:
  frames: 300
  episode_len: 100  # 3 episodes (the validation split needs whole held-out episodes)
data:
  val_fraction: 0.2
vqvae:
  model:
    hidden_channels: 16
    num_res_blocks: 1
  train:
    steps: 40
    ckpt_every: 20
    log_every: 10
    val_every: 20
    val_size: 64
policy:
  net:
    conv: [8]
    compressor: [64]
    head_hidden: [16]
  cnn:
    channels: [8, 8]
    compressor: [32]
    head_hidden: [16]
  train:
    steps: 40
    ckpt_every: 20
    log_every: 10
    val_every: 20
    val_size: 64
dagger:  # one short round: the path runs, in seconds
  rounds: 1
  frames: 60
  episode_len: 30
  num_workers: 1
  select_routes: 1  # BC and the round's policy each drive one validation route
eval:
  parallel: false  # 5 one-route towns: worker start-up would cost more than it saves
  num_routes: 1
  max_steps: 30
report:
  video_max_steps: 15
