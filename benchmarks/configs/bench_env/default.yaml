# @package _global_
# python benchmarks/bench_env.py [key=value ...]
# Every key and its default: BenchEnvConfig in benchmarks/bench_env.py, or --help.
defaults:
  - /schema/bench_env@_global_
  - _self_
