# Stage 0: train the single-frame VLA (the stand-in for a pretrained pi0.5), standard + memory tasks.
# Sections map 1:1 onto nativemem_rl.train.config (model = NativeMemConfig). Override any key on the
# command line: nativemem train --config configs/train/stage0.yaml data.cache=runs/demo/cache optim.lr=1e-4
model:
  image_size: 64
  views: [image, wrist_image]
  state_dim: 16
  action_dim: 4
  chunk_size: 8
  max_words: 24
  patch_size: 16
  vision_width: 128
  vision_depth: 4
  vision_heads: 4
  width: 128
  depth: 4
  heads: 4
  action_head: flow
  head_depth: 2
data:
  cache: runs/pipeline/cache
  batch_size: 32
optim:
  steps: 2000
  lr: 3.0e-4
  weight_decay: 0.01
  warmup_steps: 100
  min_lr_ratio: 0.1
  clip_norm: 1.0
stage:
  stage: 0
  train_vision: true
run:
  out: runs/pipeline/stage0
  seed: 0
  threads: 1
  checkpoint_every: 250
  log_every: 20
