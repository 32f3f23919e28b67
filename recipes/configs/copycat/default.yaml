# @package _global_
# python recipes/copycat.py suite_dir=runs/table2/reduced_dagger/confounded [rows=[sw,semi]] [out_dir=DIR]
# Every key and its default: CopycatConfig in recipes/copycat.py, or --help.
# light_source=action probes under the earlier confounder design (docs/protocol.md, "The confounded suite").
defaults:
  - /schema/copycat@_global_
  - _self_
