seed: 0
threads: 2
progress: false
logger: csv
plugins: []
out_dir: <out_dir>
dataset_dir: null
vqvae_checkpoint: null
method: semi
n_s: 4
bev_size: 64
backend: local
ray:
  address: null
  num_workers: 2
  num_cpus_per_worker: 1.0
  route_batch: null
  max_retries: 1
  start_timeout_s: 300.0
collect:
  frames: 40000
  towns:
  - central
  seed: 0
  num_workers: 2
  noise: 0.1
  perturb:
    prob: 0.01
    steps: 10
    throttle: 0.5
    steer: 0.0
    brake: 0.0
  episode_len: 250
  env_options: {}
data:
  val_fraction: 0.1
  undersample:
    brake_threshold: 0.1
    steer_threshold: 0.4
    abundant_per_rare: 3.0
    brake_abundant_per_rare: null
  standstill_brake: keep
  pedal_horizon: 1
vqvae:
  model:
    num_codes: 256
    embedding_dim: 16
    in_channels: 3
    hidden_channels: 64
    num_downsamples: 2
    num_res_blocks: 2
    beta: 0.25
    ema: true
    ema_decay: 0.99
    reseed_dead_codes: true
    dead_code_steps: 200
    recon_loss: palette_ce
    decoder: cell
    class_weight_power: 0.75
    max_class_weight: 50.0
    class_weight_scale:
      background: 1.0
      road: 1.0
      route: 1.0
      marking: 1.0
      vehicle: 1.0
      ego: 1.0
      brake_light: 1.0
  train:
    steps: 3000
    batch_size: 32
    lr: 0.001
    lr_schedule: constant
    ckpt_every: 250
    resume: true
    log_every: 50
    val_every: 250
    val_size: 512
    oversample: 1.0
    probe_mask_prob: 0.6
    device: cpu
policy:
  net:
    compressor:
    - 256
    head_hidden:
    - 64
    conv:
    - 64
    - 64
    use_speed: true
    speed_scale: 0.07
    head_output: clamp
  cnn:
    channels:
    - 32
    - 64
    - 64
    - 64
    compressor:
    - 256
    head_hidden:
    - 64
    use_speed: true
    speed_scale: 0.07
    head_output: clamp
  train:
    steps: 2500
    batch_size: 32
    lr: 0.0001
    num_masks: 4
    mask_prob: 0.3
    mask_rescale: false
    mask_reference: first_frame
    ckpt_every: 500
    resume: true
    log_every: 50
    val_every: 250
    val_size: 1024
    weight_decay: 0.0
    aux_weight: 0.0
    loss_function: mse
    ema_decay: 0.0
    device: cpu
dagger:
  rounds: 2
  frames: 10000
  seed: 1000
  episode_len: 250
  num_workers: 2
  select: drive
  select_routes: 10
  select_seed: 2000
  select_seeds: []
eval:
  towns: null
  num_routes: 10
  first_route: 50
  max_steps: 300
  expert: true
  zero: true
  stop: true
  batch: 8
  batch_invariant: true
  parallel: true
  num_workers: 2
  threads: 1
  env_options: {}
report:
  title: SEMI behaviour cloning on the town suite (paper Table 2 layout)
  video: true
  video_max_steps: null
