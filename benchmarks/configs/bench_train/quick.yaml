# @package _global_
# A smoke run (was --quick): few repetitions, a small synthetic buffer.
defaults:
  - default
  - _self_

reps: 3
frames: 400
