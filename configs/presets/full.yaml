# Preset `full`: 200 episodes, 8x8 patches (64 tokens per view), memory every 4 steps with 48 slots,
# 30k / 15k / 20k steps at batch 128: sized for one GPU (run.device=auto picks CUDA when available).
collect: {episodes: 200, image_size: 64, workers: 8, noise_std: 0.05, expert_labels: true}
# tasks that need more demonstrations than the preset's: ClickButtons' binding of the instructed colours
# to the buttons took 1,024 even from privileged state (docs/RESULTS.md, "ClickButtons without vision")
task_episodes: {ClickButtons-v1: 1024}
common: [data.batch_size=128, run.log_every=50, run.checkpoint_every=1000, memory.update_every=4,
         run.threads=4, data.target=expert]
stages:
  0: [model.image_size=64, model.patch_size=8, optim.steps=30000]
  1: [optim.steps=15000, data.window=6]
  2: [optim.steps=20000, memory.capacity=48]
