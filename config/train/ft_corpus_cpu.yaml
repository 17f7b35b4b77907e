# Corpus fine-tune of the synth_flow_cpu student (issue 11, fourth session, 2026-12-23).
# Stage 2 of the CPU route: the tiny_cpu layout, initialised from the exact-motion pair run
# (train_state/synth_flow_cpu/last.pt, step 800: it reads the correlation, val flow EPE 2.168
# vs 2.784 zero motion on the synthetic pairs), then distilled from the weight-free `frames`
# teacher on the simulator corpus. N = 4096 events per stack (at 16384 a stack spans a median
# 10.8 frame intervals of this corpus, at 4096 2.6), clips of 8 frames at strides 1..4, 64x64
# crops, batch 2, AdamW 3e-4 constant after a 30-step warm-up (constant so the run can be
# resumed across sessions without a schedule end). Validation: the 8 held-aside corpus scenes
# at full sensor size against the simulator's ground truth, every 50 steps.
# The run started from the step-800 weights (train_state/synth_flow_cpu/last.pt as of ea911a3;
# that file now holds a later step of the same run).
# Status (2026-12-23, fourth session): it falls to the zero-motion floor. Val flow EPE 1.374
# (step 0), 0.965 (50), 0.926 (100), 0.921 (150, 200) against 0.921 for zero motion, and the
# step-234 student is zero motion on held-out corpus clips too (1.535 vs 1.525 px, 24 clips).
# Why (docs/training.md, "Fourth session"): on this corpus the median true motion of a training
# pair is 0.67 px, 40 % of pairs move < 0.5 px, 19 % of crop pixels have events, and the
# frames teacher is 0.39 px from the truth, so zero is the L1-cheapest answer.
#   teto simulate --corpus 56 --val 8 --out corpora/sim160 --width 160 --height 128 --no-bag
#   teto train config/train/ft_corpus_cpu.yaml [--resume] [--plot]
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
init: {alltracker: null, checkpoint: train_state/synth_flow_cpu/last.pt}
data:
  kind: corpus
  root: corpora/sim160
  split: train
  T: 8
  stride_max: 4
  crop_hw: [64, 64]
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
  every: 50
  samples: 8
  grid_step: 8
teacher:
  name: frames
loss:
  queries: 1024
  lambda_flow: 0.1
  object_from_step: 1000000
optim:
  lr: 3.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 30
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 2
  seed: 0
  out_dir: runs/ft_corpus_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 40
  threads: 1
  progress: false
