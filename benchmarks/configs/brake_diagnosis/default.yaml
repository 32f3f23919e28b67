# @package _global_
# python benchmarks/brake_diagnosis.py checkpoint=RUN/policy/policy_semi.pt vqvae=RUN/vqvae/vqvae.pt [key=value ...]
# Every key and its default: BrakeDiagnosisConfig in benchmarks/brake_diagnosis.py, or --help.
defaults:
  - /schema/brake_diagnosis@_global_
  - _self_
