# Preset `tiny` of `nativemem pipeline --preset tiny`: 3 episodes at 32x32, a ~90 k-parameter model, a few
# dozen steps per stage (a smoke run of every piece; a minute or two on 2 cores).
# collect: CollectConfig fields of the demonstrations; common: key=value overrides of every stage's
# configs/train/stageN.yaml; stages: the overrides of one stage, after the common ones.
collect: {episodes: 3, image_size: 32, workers: 1, noise_std: 0.05, expert_labels: true}
common: [data.batch_size=8, run.log_every=5, run.checkpoint_every=10, memory.update_every=4,
         optim.warmup_steps=5, optim.lr=3e-3, run.threads=1, data.target=expert]
stages:
  # the tiny model (the tests train it too: its model.* overrides), then the stage's steps
  0: [model.image_size=32, model.patch_size=16, model.vision_width=32, model.vision_depth=1,
      model.vision_heads=2, model.width=32, model.depth=2, model.heads=2, model.head_depth=1,
      model.chunk_size=4, model.mlp_ratio=2.0, optim.steps=40]
  1: [optim.steps=20, data.window=2]
  2: [optim.steps=20, memory.capacity=6]
