# effective configuration of the bundled run (config/train/tiny_cpu.yaml + the --set overrides)
model:
  B: 10
  N: 4096
  input_size:
  - 128
  - 160
  variant: concentnet
  seqlen: 8
  iters: 3
  base_channels: 8
  encoder: basic
  no_split: true
  dim: 64
  hdim: 64
  num_blocks: 2
init:
  alltracker: null
  checkpoint: null
data:
  kind: corpus
  root: /tmp/i11b/corpus
  split: train
  T: 8
  stride_max: 4
  crop_hw:
  - 64
  - 128
  n_events: 4096
  bins: 10
  seed: 0
val:
  kind: corpus
  every: 100
  samples: 4
  grid_step: 8
  root: /tmp/i11b/corpus
  split: val
  T: 8
  stride_max: 4
  crop_hw:
  - 128
  - 160
  n_events: 4096
  bins: 10
  seed: 1
teacher:
  name: frames
loss:
  gamma: 0.8
  occ_weight: 0.2
  alpha: 1.0
  lambda_flow: 0.01
  w_vis: 1.0
  w_conf: 1.0
  conf_dist_px: 12.0
  queries: 256
  object_fraction: 0.9
  object_from_step: 300
optim:
  lr: 0.0003
  weight_decay: 0.0001
  betas:
  - 0.9
  - 0.999
  eps: 1.0e-08
  warmup_steps: 30
  schedule: cosine
  min_lr_ratio: 0.1
  grad_clip: 1.0
train:
  steps: 800
  batch_size: 1
  seed: 0
  out_dir: /work/i11b_train/runs/tiny_cpu
  checkpoint_every: 25
  log_every: 5
  keep_checkpoints: 3
  precision: auto
  threads: 1
  tensorboard: true
  progress: true
