# python recipes/evaluate.py checkpoints=[a.pt,b.pt] vqvae=vqvae.pt towns=[roundabout] out_dir=runs/eval
checkpoints: []        # policy checkpoints (train_policy's policy_<method>.pt); each carries its method/seed
labels: null           # optional row names, one per checkpoint (default: the method)
vqvae: null            # VQ-VAE checkpoint for latent methods: one path, or a list aligned with checkpoints
towns: null            # null: every evaluation town
num_routes: 10         # routes per town (paper: 10)
max_steps: null        # episode cap; null: each town's own cap (paper: 2500)
expert: false          # add the privileged expert row (upper bound)
zero: false            # add the zero-action row (the floor a policy must beat)
confounded: false      # brake-light confounder in the BEV
density: 1.0           # traffic density multiplier
bev_size: null         # null: inferred from each policy (cnn image size / latent size x VQ downsampling)
env_options: {}        # more make_env options (policy_frequency, ...)
parallel: false        # ParallelEnv across routes of a town (slower on 2 cores, see evaluation.py)
num_workers: 2
retry_failed: false    # re-run routes recorded as failed in routes.jsonl
video: true            # one GIF per town of the first checkpoint's policy (route 0)
video_max_steps: null  # null: max_steps
threads: 1             # torch threads in this process
out_dir: outputs/evaluate
title: "Closed-loop evaluation (paper Table 2 layout)"

defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
