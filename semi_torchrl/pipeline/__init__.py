"""What the recipes run: typed configs (``config``), the training steps behind the train_*
recipes (``training``) and the main job's stages (``stages``). The top layer of the package."""
