# @package _global_
# The confusion_10hz preset with every drive starting braked: the car waits at its start with the
# brake held, so its previous command is a full brake and the confounded suite's light is lit on
# the first frame, in collection and in every test. A driver that reads its cause (a free road)
# pulls away; a copycat of its own brake light never does (the inertia problem of Codevilla et
# al. 2019). The expert's drives and the clean suite's frames are those of confusion_10hz
# (start_braked only sets what the light shows: tests/test_bev.py), so the clean suite's runs
# are confusion_10hz's. Results: docs/results.md, "Designs tried".
#   python benchmarks/table2.py --config-name confusion_start methods=[sw,cnn] suites=[confounded]
# Every key: semi_torchrl/pipeline/config.py (Table2Config; job: SemiBCConfig), or --help.
defaults:
  - confusion_10hz
  - _self_

preset: confusion_start
job:
  collect:
    env_options: {start_braked: true}
  eval:
    env_options: {start_braked: true}
