# @package _global_
# ~12 minutes on 2 cores: 500 BC steps per policy; a first look, not a conclusion.
defaults:
  - reduced
  - _self_

ablations: []  # a first look at the methods only
preset: quick
job:
  collect: {frames: 6000}
  vqvae: {train: {steps: 600, ckpt_every: 200, val_every: 200}}
  policy: {train: {steps: 500, ckpt_every: 250, val_every: 250}}
  eval: {num_routes: 2, max_steps: 100}
