# @package _global_
# The main job's learning recipe on the reduced preset's scale: every method gets the conv-stem
# net (the CNN keeps its own) and 2 DAgger rounds after BC, each driving 3000 frames (a quarter
# of the 12k-frame dataset, as the main job's 10k of 40k). DAgger is not the paper's method (the
# `reduced` preset is behaviour cloning alone): this preset asks whether SEMI still beats the
# baselines once every policy drives (benchmarks/results/table2_reduced_dagger_stats.md). Clean
# suite, no ablations.
defaults:
  - reduced
  - _self_

preset: reduced_dagger
suites: [clean]
ablations: []
job:
  dagger: {rounds: 2, frames: 3000}
  policy:
    net: {conv: [64, 64], compressor: [256], head_hidden: [64]}
