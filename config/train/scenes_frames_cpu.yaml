# Eighth session (issue 11), phase 2 of the scenes run: distillation from the weight-free RGB
# teacher. The same bench-like clips as config/train/scenes_cpu.yaml (kind: scenes, 160x128,
# T = 12 at 30 Hz, N = 4096, the runtime's padded windows), but the targets come from the
# `frames` teacher (chained DIS flow on the RGB frames rendered at the output times, with
# forward-backward visibility and confidence; data.rgb: true renders them) instead of the
# simulator's exact tracks, so the student learns only what an RGB teacher gives (the paper's
# set-up); validation still scores against the exact tracks. The same data seed, so the clips
# are the phase-1 clips (in the same cache) with the teacher's targets.
# Init: the phase-1 checkpoint picked on the selection seeds (a local file of the session,
# out/runs8/scenes_phase1.pt: scenes_cpu.yaml's run, exact-track targets).
#   teto train config/train/scenes_frames_cpu.yaml [--resume]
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
init: {alltracker: null, checkpoint: out/runs8/scenes_phase1.pt}
data: {kind: scenes, length: 100000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
       rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 0, rgb: true,
       cache_dir: out/scene_cache}
val: {kind: scenes, length: 1000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
      rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 99,
      cache_dir: out/scene_cache,
      every: 100, samples: 6, grid_step: 8}
teacher: {name: frames}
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
  out_dir: out/runs8/scenes_frames_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 100
  threads: 1
  progress: false
