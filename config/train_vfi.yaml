# teto train-vfi: LoRA fine-tuning of TETO-VFI (Wan2.1-Fun-V1.1-1.3B-InP) on BS-ERGB.
# Values are the paper appendix's unless said otherwise. Relative paths: from this file.
model_dir: /path/to/Wan2.1-Fun-V1.1-1.3B-InP-teto   # local folder, layout in docs/vfi_diffusion.md
data: /path/to/bs_ergb/3_TRAINING                   # BS-ERGB split / sequence folder(s) or bag(s); a list is fine
images_topic: null      # bags with several image / event topics: which ones
events_topic: null
out: runs/train_vfi                                  # logs + checkpoints; resumes from out/last.pt
layout: bs_ergb
steps: 20000            # not given in the paper
lr: 1.0e-4
size: [480, 832]
ratios: [1, 3, 6, 14]
lora_rank: 32
attn_weight: 0.01
attn_layer: 18
attn_heads: [5, 8, 10]
n_queries: 128          # per direction and clip; not given in the paper
flow_backend: classical # or teto (with flow_options: {checkpoint: ...})
flow_options: {}
prompt: ""
seed: 0
device: auto            # CUDA when present
dtype: auto             # bfloat16 on CUDA
log_every: 10
checkpoint_every: 500
gradient_checkpointing: true
