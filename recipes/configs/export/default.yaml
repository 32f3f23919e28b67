# @package _global_
# python recipes/export.py dataset_dir=DIR dataset_id=NS/NAME-v0 [root=MINARI_ROOT] [overwrite=true]
# python recipes/export.py direction=import dataset_id=NS/NAME-v0 out_dir=DIR [root=MINARI_ROOT]
# The Minari layout (observations, actions, infos, metadata): semi_torchrl/data/minari_io.py.
# Every key and its default: semi_torchrl/pipeline/recipe_configs.py (ExportConfig), or --help.
defaults:
  - /schema/export@_global_
  - _self_
