# @package _global_
# python benchmarks/bench_train.py [key=value ...]
# Every key and its default: BenchTrainConfig in benchmarks/bench_train.py, or --help.
defaults:
  - /schema/bench_train@_global_
  - _self_
