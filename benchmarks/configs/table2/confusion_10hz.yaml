# @package _global_
# The confusion preset at a 10 Hz control rate (5 Hz there): the driver's brake persists over
# more frames (P(brake_t | brake_t-1) 0.89 against 0.73, the light's AUC 0.94 against 0.88 in
# 3k-frame samples), so a cloner that reads the light of its own previous command is rewarded
# more often in the data and released less often. Everything measured in seconds stays: the same
# driving time per dataset (frames x2), per episode and per recovery perturbation, the same frame
# cap of 60 s, the same epochs over the data (BC steps x2). The physics keep 3 substeps per step.
# One suite-seed with SW and the CNN: about 15 min of stage time (data 11, SW 2.8, CNN 1.8) with
# the two suites side by side on 2 idle cores; results: docs/results.md, "Designs tried".
#   python benchmarks/table2.py --config-name confusion_10hz methods=[sw,cnn] ablations=[]
# Every key: semi_torchrl/pipeline/config.py (Table2Config; job: SemiBCConfig), or --help.
defaults:
  - confusion
  - _self_

preset: confusion_10hz
job:
  collect:
    frames: 24000
    episode_len: 500
    perturb: {steps: 20}
    env_options: {policy_frequency: 10, simulation_frequency: 30}
  policy:
    train: {steps: 3000, ckpt_every: 1000, val_every: 1000}
  eval:
    max_steps: 600
    env_options: {policy_frequency: 10, simulation_frequency: 30}
