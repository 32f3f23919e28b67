# @package _global_
# python recipes/summarize.py dataset_dir=DIR [json=true] [contact_sheet=PNG n=16] [verify=full|cheap|none]
# Every key and its default: semi_torchrl/pipeline/config.py, or --help.
# The "brake light:" lines: semi_torchrl/data/inspection.py, confounder_strength (brake = brake > brake_threshold).
defaults:
  - /schema/summarize@_global_
  - _self_
