# @package _global_
# ~71 min on a 2-core machine (stage times summed): the clean suite with every
# method and the five SEMI ablations x 3 seeds (54.3 min), the confounded suite's SW and SEMI
# rows (16.2 min; all five there would add ~30 min). The two suites run side by side
# (all five methods on both) took 66 min of wall time. Small-sample: see the stats files' power.
# Every key: semi_torchrl/pipeline/config.py (Table2Config; job: SemiBCConfig), or --help.
defaults:
  - /schema/table2@_global_
  - _self_

preset: reduced
seeds: [0, 1, 2]
suite_methods: {confounded: [sw, semi]}  # all five: suite_methods.confounded=[cnn,oreo,sw,semi,dropout]
job:
  progress: false
  logger: none
  collect:
    frames: 12000
  vqvae:  # the main job's VQ-VAE (a smaller one does not reach 0.9 vehicle recall)
    # Table 1's K = 128 codes and the class weights of every committed reduced* result, pinned
    # against a change of the recipes' default (256 codes: benchmarks/results/evidence_codes.md;
    # power 1.0: benchmarks/results/evidence_class_weight_power.md; a route factor 1.5:
    # benchmarks/results/evidence_route_class_factor.md)
    model: {num_codes: 128, class_weight_power: 0.75, class_weight_scale: {route: 1.0}}
    train: {ckpt_every: 500, val_every: 500}
  # Table 2 measures the paper's method: behaviour cloning alone, an MLP compressor (the main
  # job's default adds a conv stem and DAgger rounds; its committed results are these settings').
  dagger: {rounds: 0}
  policy:
    net: {conv: [], compressor: [256, 128], head_hidden: [64]}
    cnn: {channels: [16, 32, 32], compressor: [128], head_hidden: [64]}
    # Table 1's mask rate (the recipes' default is 0.3: benchmarks/results/evidence_mask_prob.md); the ablation
    # rows semi_p03 / semi_p08 move it
    train: {steps: 1500, ckpt_every: 500, val_every: 500, val_size: 256, mask_prob: 0.6}
  eval:
    num_routes: 3
    max_steps: 150
    # every committed reduced* / quick result was evaluated batched (one encoder and
    # policy call for the batch), pinned against the recipes' default (true: each route alone)
    batch_invariant: false
  report:
    video: false
# One VQ-VAE per suite (a per-seed one costs ~5.6 min more per seed and suite; the full preset
# trains one per seed).
vqvae_per_seed: false
# SEMI ablations on the clean suite, every seed, paired with the semi row:
# table2_reduced_ablations.*
ablation_suites: [clean]
ablations: [semi_p03, semi_p08, semi_masks1, semi_per_frame, semi_no_speed]  # ablation_rows
