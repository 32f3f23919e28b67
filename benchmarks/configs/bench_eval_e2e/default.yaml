# @package _global_
# python benchmarks/bench_eval_e2e.py [key=value ...]
# Every key and its default: BenchEvalE2EConfig in benchmarks/bench_eval_e2e.py, or --help.
defaults:
  - /schema/bench_eval_e2e@_global_
  - _self_
