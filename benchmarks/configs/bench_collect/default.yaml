# @package _global_
# python benchmarks/bench_collect.py [key=value ...]
# Every key and its default: BenchCollectConfig in benchmarks/bench_collect.py, or --help.
defaults:
  - /schema/bench_collect@_global_
  - _self_
