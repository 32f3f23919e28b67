# BC policy settings shared by recipes/train_policy.py and recipes/semi_bc.py (group "shared/policy", placed at key "policy").
net:                   # SEMIPolicy kwargs (latent methods); latent_shape and n_s come from the data
  compressor: [512, 256]
  head_hidden: [64]
  use_speed: true
cnn:                   # CNNPolicy kwargs (method=cnn); image_size comes from the data
  channels: [32, 64, 64, 64]
  compressor: [256]
  head_hidden: [64]
  use_speed: true
train:                 # semi_torchrl.training.PolicyTrainConfig (method, seed, num_codes filled in)
  steps: 2500           # val loss plateaus after ~1k steps on 16-20k frames
  batch_size: 32       # Table 1 (sequences per batch, before x num_masks)
  lr: 1.0e-4           # Table 1 says 1e-7; with Adam that barely moves the weights (see paper preset)
  num_masks: 4         # Table 1
  mask_prob: 0.6       # Table 1
  ckpt_every: 500
  log_every: 50
  val_every: 250
  val_size: 1024
