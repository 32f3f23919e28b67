# VQ-VAE settings shared by recipes/train_vqvae.py and recipes/semi_bc.py (config group "shared/vqvae", placed at key "vqvae").
model:                 # semi_torchrl.vqvae.VQVAEConfig
  num_codes: 128       # K, Table 1 Num_embeddings
  embedding_dim: 16    # D, Table 1 Embedding dimension
  hidden_channels: 64
  num_downsamples: 2   # 64x64 BEV -> 16x16 latent grid
  num_res_blocks: 2
  beta: 0.25
  ema: false
  reseed_dead_codes: true   # re-seed unused codes from encoder outputs (perplexity ~5 -> ~80 of 128 in 600 steps)
train:                 # semi_torchrl.training.VQTrainConfig (seed comes from the top-level seed)
  steps: 1500
  batch_size: 32
  lr: 1.0e-3
  ckpt_every: 250
  log_every: 50
  val_every: 250
  val_size: 512
