# @package _global_
# A code-path check (a few minutes): tiny data, nets and routes.
defaults:
  - reduced
  - _self_

ablations: []  # none unless asked for (tests/test_table2.py asks for one)
preset: smoke
seeds: [0, 1]
job:
  bev_size: 32
  collect: {frames: 300, num_workers: 1, episode_len: 100}
  vqvae:
    model: {hidden_channels: 16, num_res_blocks: 1}
    train: {steps: 20, ckpt_every: 10, log_every: 10, val_every: 10, val_size: 32}
  policy:
    net: {conv: [], compressor: [32], head_hidden: [16]}
    cnn: {channels: [8, 8], compressor: [16], head_hidden: [16]}
    train: {steps: 10, ckpt_every: 10, log_every: 5, val_every: 10, val_size: 32}
  eval: {num_routes: 1, max_steps: 20}
