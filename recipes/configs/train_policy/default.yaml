# @package _global_
# python recipes/train_policy.py dataset_dir=DIR vqvae=VQVAE.pt method=semi out_dir=DIR [key=value ...]
defaults:
  - /shared/policy@policy: default
  - _self_

dataset_dir: ???        # required: a dataset written by semi_torchrl.dataset.collect
vqvae: null             # VQ-VAE checkpoint (train_vqvae's vqvae.pt); required unless method=cnn
method: semi            # cnn | oreo | sw | semi | dropout
n_s: 4                  # frames per sequence (Table 1 Sequence_length); oreo/cnn use 1
out_dir: runs/policy    # policy_<method>.pt, figures, logs/, latents/ (the encoded dataset)
latents_dir: null       # where the encoded dataset is cached (null: <out_dir>/latents)
seed: 0
threads: 1
progress: true
logger: csv             # csv | tensorboard | none
data:
  val_fraction: 0.1     # last 10 % of the episodes held out for validation
  undersample: null     # kwargs of dataset.undersample_indices; null: every training frame
