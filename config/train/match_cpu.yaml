# Seventh session (issue 11): scenes_cpu.yaml with model.match_radius 6. A window that the
# tracker starts from zero motion (the first window of a clip / of the live tracker) starts
# instead from the local matching flow (AllTracker.match_flow: soft-argmax of the level-0
# correlation over a 13x13 window of 1/8 cells, no weights), supervised as iteration 0 by the
# flow and track losses, so that the encoder gets the flow loss's gradient through the
# correlation from the first step (GMFlow-style matching, kept local). Everything else is
# scenes_cpu.yaml (clips made the way `teto bench track` makes its cases); initialised from
# that run's step 409 (train_state/scenes_cpu/last.pt; match_radius has no weights).
# Result (docs/training.md, "Seventh session"): above zero motion on validation after 250+
# steps; not bundled.
#   teto train config/train/match_cpu.yaml [--resume]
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
  match_radius: 6
init: {alltracker: null, checkpoint: train_state/scenes_cpu/last.pt}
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
  lr: 2.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 20
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 2
  seed: 0
  out_dir: out/runs7/match_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 100
  threads: 1
  progress: false
