# Sixth session (issue 11): train on clips made the way `teto bench track` makes its cases.
# kind: scenes (teto_ros/train/scenes.py) simulates a make_scene preset per sample (80 %
# ego_objects, 10 % ego_only, 10 % objects_only; 1-4 objects; background kind and cell drawn;
# speed log-uniform 0.7-4.5, the bench's cells are speed 1 and 3) at the bench's 160x128 with
# the default sensor settings, samples T = 12 outputs at 30 Hz (the bench's output rate: two
# of the runtime's 8-frame windows, stride 4) and stacks each with exp_stack from the newest
# N = 4096 events at or before the output time (the bench's --n-events). prefix_range: a
# sample keeps its first L = 3..12 frames and repeats frame L-1 to 12, so frame L-1 of the
# training forward is exactly the live tracker's output for it (no look-ahead; tested). Targets: the exact tracks of every pixel of
# frame 0 (flow from frame 0 and visibility) through the `synthetic` teacher. Scene seeds are
# >= 50,000,000, far from the bench's test (101-104) and selection (201-202) seeds.
# Init: the best event-stack student of the fifth session (synth_events_lowc_cpu step 700, a
# local file of that session: /work/wttrain/out/runs5/lowc_best.pt).
#   python -m teto_ros.train.scenes config/train/scenes_cpu.yaml &   # optional cache prefill
#   teto train config/train/scenes_cpu.yaml [--resume]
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
init: {alltracker: null, checkpoint: out/runs6/lowc_best.pt}
data: {kind: scenes, length: 100000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
       rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 0,
       cache_dir: out/scene_cache}
val: {kind: scenes, length: 1000, T: 12, crop_hw: [128, 160], bins: 10, n_events: 4096,
      rate_hz: 30.0, speed_range: [0.7, 4.5], prefix_range: [3, 12], seed: 99,
      cache_dir: out/scene_cache,
      every: 100, samples: 6, grid_step: 8}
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
  out_dir: out/runs6/scenes_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 100
  threads: 1
  progress: false
