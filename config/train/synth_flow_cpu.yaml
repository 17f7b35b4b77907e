# Diagnostic configuration (issue 11, 2026-12-23, third session): can the tiny_cpu student learn
# two-frame flow at all from scratch on this CPU? Synthetic clips with exactly known motion (a
# translating texture + a square, up to 4 px/frame, "event stacks" = signed brightness changes;
# teto_ros/train/synthetic.py), T = 2 (one flow per sample, the cheapest step), batch 4, exact
# ground truth as the teacher, AdamW 5e-4. The same student layout as tiny_cpu.yaml.
# Validation: 16 held-out synthetic pairs (zero motion scores ~2.8 px there).
#   teto train config/train/synth_flow_cpu.yaml [--resume]
model:
  B: 10
  N: 16384
  input_size: [64, 64]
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
data: {kind: synthetic, length: 100000, T: 2, crop_hw: [64, 64], bins: 10, max_speed: 4.0, seed: 0}
val: {kind: synthetic, length: 16, T: 2, crop_hw: [64, 64], bins: 10, max_speed: 4.0, seed: 99,
      every: 100, samples: 16, grid_step: 8}
teacher: {name: synthetic}
loss:
  queries: 256
  lambda_flow: 0.1
  object_from_step: 1000000
optim:
  lr: 5.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 50
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 4
  seed: 0
  out_dir: runs/synth_flow_cpu
  checkpoint_every: 100
  log_every: 10
  keep_checkpoints: 2
  threads: 1
  progress: false
