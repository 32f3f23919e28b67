# @package _global_
# python benchmarks/diagnostics/crash_diagnosis.py checkpoint=RUN/policy/policy_semi.pt vqvae=RUN/vqvae/vqvae.pt [key=value ...]
# Every key and its default: CrashDiagnosisConfig in benchmarks/diagnostics/crash_diagnosis.py, or --help.
defaults:
  - /schema/crash_diagnosis@_global_
  - _self_
