# @package _global_
# Table 2 where causal confusion can bite: the paper's recipe (behaviour cloning alone, Table 1's
# mask rate and codebook, as the reduced preset), on data where the confounded suite's brake
# light is a strong proxy of the label (the light shows the driver's previous *commanded* brake:
# docs/protocol.md, "The confounded suite"). Each seed has its own collection, dataset and
# VQ-VAE, so the data's variance is in the intervals; the frame cap of 300 (60 s) lets a copycat
# loop end in "blocked" (30 s without progress) instead of the cap.
#   python benchmarks/table2.py --config-name confusion methods=[sw,cnn] results_stem=table2_confusion_proof
#   python benchmarks/table2.py --config-name confusion          # every method and semi_per_frame
# Every key: semi_torchrl/pipeline/config.py (Table2Config; job: SemiBCConfig), or --help.
defaults:
  - reduced
  - _self_

preset: confusion
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
suite_methods: {confounded: null}  # every method on both suites (the reduced preset runs two there)
data_per_seed: true
ablations: [semi_per_frame]
ablation_suites: [clean, confounded]
job:
  eval:
    num_routes: 3
    max_steps: 300
