# @package _global_
# python recipes/train_vqvae.py dataset_dir=DIR out_dir=DIR [--config-name paper] [key=value ...]
defaults:
  - /shared/vqvae@vqvae: default
  - _self_

dataset_dir: ???        # required: a dataset written by semi_torchrl.dataset.collect
out_dir: runs/vqvae     # vqvae.pt, reconstructions.png, logs/
seed: 0
threads: 1
progress: true
logger: csv             # csv | tensorboard | none
val_fraction: 0.1       # last 10 % of the episodes held out (validation loss, figures)
