# Ninth session (issue 11): scenes_cpu.yaml with a matching encoder and the matching start.
# The encoder (ConcentrationNet + basic encoder) comes from the matching probe
# (python -m teto_ros.train.match_probe: the encoder alone trained with a soft cross-entropy on
# its level-0 correlation window), the update block and heads from scenes_cpu step 1020, and
# model.match_radius 3: a window that starts from zero motion starts from the encoder's
# soft-argmax matching flow (supervised as iteration 0). This run fine-tunes the whole student
# so that the update block and the visibility / confidence heads learn the new features.
# Result: docs/training.md, "Ninth session".
#   teto train config/train/matchpre_cpu.yaml [--resume]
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
  dim: 32
  hdim: 32
  num_blocks: 2
  corr_levels: 3
  corr_radius: 3
  match_radius: 3
init: {alltracker: null, checkpoint: train_state/matchpre_cpu/init.pt}
data: {kind: scenes, length: 100000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
       rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 0,
       cache_dir: out/scene_cache}
val: {kind: scenes, length: 1000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
      rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 99,
      cache_dir: out/scene_cache,
      every: 50, samples: 6, grid_step: 8}
teacher: {name: synthetic}
loss:
  queries: 512
  lambda_flow: 0.1
  object_from_step: 1000000
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 20
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 2
  seed: 0
  out_dir: out/runs9/matchpre_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 100
  threads: 1
  progress: false
