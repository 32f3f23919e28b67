# python recipes/collect.py [--config-name smoke|paper] [key=value ...]
# Expert demonstrations in the training town (paper §4.2). Rerun the same command to resume.
out_dir: data/roundabout_20k   # the dataset directory (dataset.json + storage/ + contact_sheet.png)
towns: [roundabout]            # training town(s); episode g drives towns[g % len(towns)]
frames: 20000                  # at least this many frames (whole episodes); a few minutes on 2 cores
seed: 0                        # collection seed (evaluation seeds are refused)
num_workers: 1                 # collector processes; the data do not depend on it (2: see paper.yaml)
noise: 0.0                     # DART std on the executed action (labels stay the expert's)
env_options:                   # DrivingEnv options (expert is always on)
  bev_size: 64
progress: true                 # tqdm bar with frames/s
contact_sheet: 16              # frames in contact_sheet.png (0: none)
threads: 1                     # torch threads in the main process

defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    chdir: false
