# @package _global_
# python benchmarks/copycat_diagnosis.py suite_dir=runs/table2/reduced_dagger/confounded [key=value ...]
# Every key and its default: CopycatDiagnosisConfig in benchmarks/copycat_diagnosis.py, or --help.
defaults:
  - /schema/copycat_diagnosis@_global_
  - _self_
