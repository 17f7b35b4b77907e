# Fifth session (issue 11): the synth_flow_cpu task on the runtime representation. The first
# synthetic runs fed the student dense brightness-change "stacks" (disjoint spans, oldest
# first), which is not what the corpus loader and the live pipeline give it (exp_stack:
# nested suffixes of the newest N events, channel 0 the newest, integer polarity sums, ~20 %
# of the pixels non-zero). stacks: events renders the same translating texture + square
# finely in time, simulates events with teto_ros.sim.esim and builds every stack with
# teto_ros.events.stack.exp_stack; N = uniform(0.2, 1.5) x crop area. Exact flow as the
# teacher. Fine-tuned from the synth_flow_cpu student (step 2050, which reads the correlation
# on the brightness pairs; a local file of the session, see docs/training.md "Fifth session").
#   teto train config/train/synth_events_cpu.yaml [--resume]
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
init: {alltracker: null, checkpoint: out/runs5/r160_237.pt}
data: {kind: synthetic, length: 100000, T: 2, crop_hw: [128, 160], bins: 10, max_speed: 4.0,
       seed: 8, stacks: events, events_per_px: [0.15, 0.8], history: 2.0, substeps: 4, texture: sim, texture_cell: [2.0, 12.0], contrast: [0.15, 1.0]}
val: {kind: synthetic, length: 16, T: 2, crop_hw: [128, 160], bins: 10, max_speed: 4.0, seed: 99,
      stacks: events, events_per_px: [0.15, 0.8], history: 2.0, substeps: 4, texture: sim, texture_cell: [2.0, 12.0], contrast: [0.15, 1.0], every: 50, samples: 8,
      grid_step: 8}
teacher: {name: synthetic}
loss:
  queries: 256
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
  out_dir: out/runs5/synth_events_lowc_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 40
  threads: 1
  progress: false
