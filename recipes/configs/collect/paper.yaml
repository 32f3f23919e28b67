# The paper's dataset size: ~100k frames in the training town (§4.2).
defaults:
  - default
  - _self_

out_dir: data/roundabout_100k
frames: 100000
num_workers: 2   # ~1.45x the steady frames/s of one worker here (bench_collect), worth its ~15 s start-up
