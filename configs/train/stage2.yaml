# Stage 2: tokenizer frozen; memory = cached q̂ (nativemem cache-tokens) of the first frame and every
# `memory.update_every`-th frame up to now, at most `memory.capacity` slots; fine-tune VLA backbone, head, W_mem, b_mem.
data:
  cache: runs/pipeline/cache
  batch_size: 32
memory:
  update_every: 4
  capacity: 16
  pin_first: true
optim:
  steps: 1000
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  min_lr_ratio: 0.1
  clip_norm: 1.0
stage:
  stage: 2
  init: runs/pipeline/stage1/model
  train_vision: true
run:
  out: runs/pipeline/stage2
  seed: 0
  threads: 1
  checkpoint_every: 250
  log_every: 20
