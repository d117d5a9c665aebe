# Stage 1: VLA frozen; train the memory tokenizer (E_mem, q_mem) and W_mem, b_mem through the VLA's own
# action loss. History = first frame + `window` recent frames at the memory rate (memory.update_every)
# + the current frame.
# The model comes from stage.init (the stage 0 checkpoint). GroceryCheckout stays unseen here.
data:
  cache: runs/pipeline/cache
  exclude_tasks: [GroceryCheckout-v1]
  batch_size: 32
  window: 4
memory:
  update_every: 4
optim:
  steps: 1000
  lr: 3.0e-4
  weight_decay: 0.01
  warmup_steps: 50
  min_lr_ratio: 0.1
  clip_norm: 1.0
stage:
  stage: 1
  init: runs/pipeline/stage0/model
run:
  out: runs/pipeline/stage1
  seed: 0
  threads: 1
  checkpoint_every: 250
  log_every: 20
