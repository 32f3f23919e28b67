# @package _global_
# python benchmarks/bench_table2_ray.py [key=value ...]
# Every key and its default: BenchTable2RayConfig in benchmarks/bench_table2_ray.py, or --help.
defaults:
  - /schema/bench_table2_ray@_global_
  - _self_
