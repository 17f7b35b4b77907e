# Corpus fine-tune on PAIRS (issue 11, fourth session, 2026-12-23): the synth_flow_cpu student
# (two-frame exact-motion pairs, step 900) fine-tuned on two-frame clips (T = 2, strides 1..4)
# of the simulator corpus: the task it learned, on real simulated event stacks (N = 4096),
# distilled from the weight-free `frames` teacher; batch 4, AdamW 1e-4 constant after 30
# warm-up steps. (ft_corpus_cpu.yaml, T = 8 at 3e-4 batch 2, fell to the zero-motion floor
# within 150 steps.) Validation: 8 held-aside corpus scenes, T = 8, simulator ground truth.
# Status (2026-12-23, fourth session): also the zero-motion floor. Val flow EPE 1.274 (step 0),
# 0.999 (50), 0.931 (100), 0.923 (150) vs 0.921 zero; on held-out bench scenes (teto bench
# track, seeds 201-203) step 100 scores EPE 0.662 / delta_avg 0.562 = zero motion's 0.661 /
# 0.562. With the curated pool (--set data.pool=POOL --set loss.object_from_step=0; teto
# curate --frames 8 --crop 64 64 --every 4: 308 crops, median motion 1.04 px) it falls more
# slowly (1.043 at step 100) but is zero motion on the bench seeds as well (0.664 / 0.562).
# The init checkpoint is a local file of that session (step 900 of the synth_flow_cpu run);
# train_state/synth_flow_cpu/last.pt is a later step of the same run.
#   teto train config/train/ft_pairs_cpu.yaml [--resume]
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
  T: 2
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
  lr: 1.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 30
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 4
  seed: 0
  out_dir: runs/ft_pairs_cpu
  checkpoint_every: 50
  log_every: 10
  keep_checkpoints: 40
  threads: 1
  progress: false
