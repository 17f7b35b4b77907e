# The paper's setting (TETO appendix "Training"), for a GPU: the default AllTracker layout
# initialised from the official alltracker.pth (a local file; nothing is downloaded), 16-frame
# clips at 384x512 from event-dense crops, N = 300 000 events in B = 10 bins, the frozen
# AllTracker teacher on the RGB frames (4 iterations), AdamW 1e-5, batch 1, 20 000 steps, bf16,
# lambda = 0.01, motion-aware query sampling from step 6 000.
#   teto train config/train/teto.yaml            (one GPU)
#   torchrun --nproc_per_node N -m teto_ros train config/train/teto.yaml
model:
  B: 10
  N: 300000
  input_size: [384, 512]
  variant: concentnet
  seqlen: 16
  iters: 4
init:
  alltracker: weights/alltracker.pth
data:
  kind: corpus
  root: corpora/paired
  split: train
  T: 16
  stride_max: 4
  crop_hw: [384, 512]
  n_events: 300000
  bins: 10
  pool: corpora/paired/pool.npz
  seed: 0
val:
  kind: corpus
  root: corpora/sim640
  split: val
  T: 16
  crop_hw: [384, 512]
  n_events: 300000
  bins: 10
  every: 1000
  samples: 8
teacher:
  name: alltracker
  checkpoint: weights/alltracker.pth
  iters: 4
loss:
  gamma: 0.8
  occ_weight: 0.2
  lambda_flow: 0.01
  queries: 1024
  object_fraction: 0.9
  object_from_step: 6000
optim:
  lr: 1.0e-5
  weight_decay: 1.0e-4
  warmup_steps: 0
  schedule: constant
  grad_clip: 1.0
train:
  steps: 20000
  batch_size: 1
  out_dir: runs/teto
  checkpoint_every: 1000
  log_every: 20
  precision: auto
