# @package _global_
# python benchmarks/bench_towns.py [key=value ...]
# Every key and its default: BenchTownsConfig in benchmarks/bench_towns.py, or --help.
defaults:
  - /schema/bench_towns@_global_
  - _self_
