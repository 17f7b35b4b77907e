# A student meant to train on a 2-core CPU in hours (issue 11). The AllTracker-tiny encoder
# layout (residual CNN, no feature split) at quarter width (dim = hdim = 32), 2 refinement block
# pairs, a 3-level correlation pyramid of radius 3, K = 3 iterations, a ConcentrationNet with
# base 8: 600,005 parameters, ~0.4 CPU-s per step. Clips of 8 frames (window 8 / stride 4),
# 64x64 crops of the 160x128 simulator corpus, N = 16384 events per stack (0.8 per pixel; the
# paper's density is ~1), the weight-free `frames` teacher on the RGB frames. From scratch (no
# AllTracker weights can be downloaded here), so a larger learning rate than the paper's
# fine-tuning value, a dense flow term (lambda_flow 0.1, not the paper's 0.01) and 1024 queries
# for more supervision per step. Validation: 8 held-aside scenes at full sensor size with the
# simulator's ground truth.
# Status (2026-12-23): 300 steps gave val flow EPE 1.551 against 1.428 for zero motion. Like
# every CPU run so far, it collapses to near-zero flow (docs/training.md, "Second session").
# Its resume state is train_state/tiny_cpu/. Third session: the same collapse happens with exact
# targets, RGB input and even perfect matching features (a from-scratch plateau, not a data bug);
# at N = 16384 a stack spans ~11 frame intervals of this corpus (use N ~ 2-4k next).
#   teto simulate --corpus 56 --val 8 --out corpora/sim160 --width 160 --height 128 --no-bag
#   teto train config/train/tiny_cpu.yaml [--resume] [--plot]
model:
  B: 10
  N: 16384
  input_size: [128, 160]
  variant: concentnet
  seqlen: 8
  iters: 3
  base_channels: 8
  encoder: basic
  no_split: true
  dim: 32
  hdim: 32
  num_blocks: 2
  corr_levels: 3
  corr_radius: 3
data:
  kind: corpus
  root: corpora/sim160
  split: train
  T: 8
  stride_max: 4
  crop_hw: [64, 64]
  n_events: 16384
  bins: 10
  seed: 0
val:
  kind: corpus
  root: corpora/sim160
  split: val
  T: 8
  stride_max: 4
  crop_hw: [128, 160]
  n_events: 16384
  bins: 10
  seed: 1
  every: 100
  samples: 8
  grid_step: 8
teacher:
  name: frames
loss:
  queries: 1024
  lambda_flow: 0.1
  object_from_step: 300
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 100
  schedule: cosine
  min_lr_ratio: 0.1
  grad_clip: 1.0
train:
  steps: 4000
  batch_size: 1
  seed: 0
  out_dir: runs/tiny_cpu
  checkpoint_every: 100
  log_every: 10
  keep_checkpoints: 3
  threads: 1
