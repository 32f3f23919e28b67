# @package _global_
# The main job: python recipes/semi_bc.py [--config-name smoke|paper] [key=value ...] out_dir=DIR
# Stages: collect -> vqvae -> encode -> policy -> evaluate -> report (each reused when finished).
defaults:
  - /shared/vqvae@vqvae: default
  - /shared/policy@policy: default
  - _self_

out_dir: runs/semi_bc   # one directory per run: config.yaml, stages.jsonl, timings.md, report/
dataset_dir: null       # an existing dataset to reuse (the collect stage then only checks it)
method: semi            # cnn | oreo | sw | semi | dropout
n_s: 4                  # frames per sequence (Table 1 Sequence_length); oreo/cnn use 1
seed: 0                 # training seed (VQ-VAE and policy); also the evaluation seed label
bev_size: 64            # BEV pixels (collection and evaluation)
threads: 1              # torch threads (2 threads on a 2-core box run ~6x slower here: oversubscription)
progress: true          # tqdm bars
logger: csv             # csv | tensorboard | none (training scalars under <stage>/logs/)

collect:                # semi_torchrl.dataset.collect
  frames: 20000         # ~3.5 min with 2 workers
  towns: [roundabout]   # training town(s)
  seed: 0
  num_workers: 2
  noise: 0.1            # DART std of the executed action (labels stay the expert's): recovery
                        # data; 16k frames, 3 routes/town: SEMI avg timesteps 42 (noise 0) -> 85
  env_options: {}       # more make_env options (density, confounded, ...)

data:
  val_fraction: 0.1     # last 10 % of the episodes held out for validation
  undersample:          # dataset.undersample_indices kwargs (§3.3 rare-event undersampling); null: off
    brake_threshold: 0.1
    steer_threshold: 0.3    # rare = brake > 0.1 or |steer| > 0.3. On the default 20k DART dataset
                            # 28 % of frames are rare (1 : 2.6), so 1 : 3 still keeps every frame
    abundant_per_rare: 3.0  # paper: rare : abundant = 1 : 3

eval:                   # semi_torchrl.evaluation.evaluate_policy
  towns: null           # null: every evaluation town
  num_routes: 10        # paper: 10 pre-computed routes per town
  max_steps: 300        # episode cap per route (null: each town's own cap)
  expert: true          # the privileged expert row (upper bound)
  zero: true            # the zero-action row (the floor a policy must beat)
  parallel: false
  num_workers: 2
  threads: 1            # torch threads while evaluating (the env is the bottleneck)
  env_options: {}

report:
  title: "SEMI behaviour cloning on highway-env towns (paper Table 2 layout)"
  video: true           # one GIF per town of the trained policy (route 0)
  video_max_steps: null # null: eval.max_steps
