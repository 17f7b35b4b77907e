# A student that trains on a 2-core CPU in hours (issue 11): the AllTracker-tiny encoder layout
# (residual CNN, no feature split) at half width, 2 refinement block pairs, K = 3 iterations,
# a ConcentrationNet with base 8, clips of 8 frames (window 8 / stride 4), 64x128 crops of the
# 160x128 simulator corpus, the weight-free `frames` teacher on the RGB frames. From scratch
# (no AllTracker weights can be downloaded here), hence a larger learning rate than the
# paper's fine-tuning value. Validation: 4 held-aside scenes at full sensor size with the
# simulator's ground truth.
#   teto simulate --corpus 56 --val 8 --out corpora/sim160 --width 160 --height 128 --no-bag
#   teto train config/train/tiny_cpu.yaml [--resume] [--plot]
model:
  B: 10
  N: 4096
  input_size: [128, 160]
  variant: concentnet
  seqlen: 8
  iters: 3
  base_channels: 8
  encoder: basic
  no_split: true
  dim: 64
  hdim: 64
  num_blocks: 2
data:
  kind: corpus
  root: corpora/sim160
  split: train
  T: 8
  stride_max: 4
  crop_hw: [64, 128]
  n_events: 4096
  bins: 10
  seed: 0
val:
  kind: corpus
  root: corpora/sim160
  split: val
  T: 8
  stride_max: 4
  crop_hw: [128, 160]
  n_events: 4096
  bins: 10
  seed: 1
  every: 100
  samples: 4
  grid_step: 8
teacher:
  name: frames
loss:
  queries: 256
  object_from_step: 300
optim:
  lr: 3.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 30
  schedule: cosine
  min_lr_ratio: 0.1
  grad_clip: 1.0
train:
  steps: 1000
  batch_size: 1
  seed: 0
  out_dir: runs/tiny_cpu
  checkpoint_every: 25
  log_every: 5
  keep_checkpoints: 3
  threads: 1
