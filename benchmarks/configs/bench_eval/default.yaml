# @package _global_
# python benchmarks/bench_eval.py [key=value ...]
# Every key and its default: BenchEvalConfig in benchmarks/bench_eval.py, or --help.
defaults:
  - /schema/bench_eval@_global_
  - _self_
