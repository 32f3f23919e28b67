# @package _global_
# SEMI vs SW sized for the paper's effect: the reduced run this preset was sized from (its
# power analysis: benchmarks/results/table2_reduced_stats.md, "Power", since re-run) needs
# ~7 seeds x 6 routes per town (210 tests) to detect a 45 % lower Total collision rate than
# SW's with 80 % power (per-test estimate: 6 x 4). Same data, VQ-VAE and training as reduced;
# only SW and SEMI, clean suite. 33.1 min on a 2-core machine (its own dataset and VQ-VAE;
# benchmarks/results/table2_powered.md).
defaults:
  - reduced
  - _self_

preset: powered
suites: [clean]
methods: [sw, semi]
seeds: [0, 1, 2, 3, 4, 5, 6]
ablations: []
job:
  eval: {num_routes: 6}
