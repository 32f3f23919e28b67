# @package _global_
# python benchmarks/bench_sim.py [key=value ...]
# Every key and its default: BenchSimConfig in benchmarks/bench_sim.py, or --help.
defaults:
  - /schema/bench_sim@_global_
  - _self_
