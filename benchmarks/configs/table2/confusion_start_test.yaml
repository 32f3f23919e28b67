# @package _global_
# The confusion_10hz preset whose tests start braked: the demonstrations are confusion_10hz's
# (every collection episode starts at a standstill with the light off), and every test starts
# as a parked car, the brake held, so the confounded suite's light is lit on its first frame. A
# policy that reads the road pulls away; a copycat of its own brake light keeps braking, which
# keeps the light lit, and never moves (the inertia problem of Codevilla et al. 2019). The
# demonstrations show a lit standstill only at restarts after waiting, where the expert
# releases. start_braked changes no frame of the clean suite (tests/test_bev.py), so the clean
# suite's tests are confusion_10hz's. Results: docs/results.md, "Designs tried".
#   python benchmarks/table2.py --config-name confusion_start_test methods=[sw,cnn] suites=[confounded]
# Every key: semi_torchrl/pipeline/config.py (Table2Config; job: SemiBCConfig), or --help.
defaults:
  - confusion_10hz
  - _self_

preset: confusion_start_test
job:
  eval:
    env_options: {start_braked: true}
