# @package _global_
# Paper scale: 100k frames, 10 routes per town, 2500-frame cap, 5 seeds (the working lr 1e-4;
# Table 1's 1e-7 is the recipes' paper preset). Hours to days on 2 cores.
defaults:
  - /schema/table2@_global_
  - _self_

preset: full
seeds: [0, 1, 2, 3, 4]
job:
  progress: false
  logger: none
  collect: {frames: 100000}  # DART noise 0.1, as every entry point
  # Table 1's K = 128 codes, as its mask rate (the recipes' default is 256:
  # benchmarks/results/evidence_codes.md)
  vqvae: {model: {num_codes: 128},
          train: {steps: 10000, ckpt_every: 500, log_every: 100, val_every: 1000, val_size: 1024}}
  dagger: {rounds: 0}  # the paper's method: behaviour cloning alone, its MLP compressor
  policy:
    net: {conv: [], compressor: [512, 256]}
    train: {steps: 20000, ckpt_every: 1000, log_every: 100, val_every: 1000, val_size: 2048,
            mask_prob: 0.6}  # Table 1's (the recipes' default is 0.3)
  # batch_invariant: each route's floats as if driven alone, so the results do not depend on how a
  # cluster batches the routes (ray.route_batch, workers); no full run existed before it.
  # The recipes' default; set here against reduced's pin to false
  eval: {num_routes: 10, max_steps: 2500, batch_invariant: true}
  report: {video: false}
# the data and the encoder are part of each seed's variance: each seed its own collection,
# dataset and VQ-VAE (benchmarks/results/table2_reduced_vqvae_per_seed_stats.md: a per-seed
# encoder alone made the seed variance an order of magnitude larger)
data_per_seed: true
ablation_suites: [clean]
ablations: [semi_p03, semi_p08, semi_masks1, semi_per_frame, semi_no_speed]  # ablation_rows
