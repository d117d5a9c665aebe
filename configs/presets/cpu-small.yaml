# Preset `cpu-small`: 64 episodes at 64x64 of the expert with DART noise (std 0.05 on its motion: 0.1 already
# broke 1 of 4 PutBackBlock episodes, 0.2 all; the clean expert action of every visited state is stored and is
# what every stage imitates: data.target=expert; clean demonstrations alone gave 0/10 closed-loop successes on
# PutBackBlock although the policy matched the expert to 0.05 on the expert's own states), the default model
# (16x16 patches, width 128) plus one layout token per view (model.layout_token: a from-scratch ViT took ~1000
# steps before its first action depended on where the block lies at all) at batch 32 and 1 thread; measured
# 3.6 / 2.0 / 3.6 steps/s for stages 0 / 1 / 2 with a 2-core machine to itself, so 4000 / 1000 / 1500 steps take
# about 19 / 8 / 7 minutes. Two tasks trained side by side ran at ~2.9 / ~1 / ~2 steps/s (stage 1 was cut from
# 2000 to 1000 steps for that reason; its loss was flat after the first few hundred steps before).
collect: {episodes: 64, image_size: 64, workers: 2, noise_std: 0.05, expert_labels: true}
common: [data.batch_size=32, run.log_every=20, run.checkpoint_every=250, memory.update_every=8,
         run.threads=1, data.target=expert]  # 2 threads ran ~7x slower on the loaded 2-core machine
stages:
  0: [model.image_size=64, model.patch_size=16, model.layout_token=true, optim.steps=4000]
  1: [optim.steps=1000, data.window=3]
  2: [optim.steps=1500, memory.capacity=16]
