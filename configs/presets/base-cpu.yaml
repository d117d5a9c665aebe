# Preset `base-cpu` of `nativemem base`: the memory-free base VLA trained once on a mix of all nine tasks
# (the stand-in for a pretrained VLA), then converted per task by `nativemem pipeline --from`. 100 expert
# demonstrations per task with DART noise (std 0.05) and the clean expert label of every visited state
# (data.target=expert), 64x64 views, the cpu-small model with the scene read-out (stage.scene_weight=1
# model.scene_token=true, chosen on the recipe proxy of docs/RESULTS.md); stage 0 is a long run of 80,000
# steps, about 20 passes over the 123k rows, as the proxy model at which PutBackBlock started (resumable
# across stops: rerun the same command), stage 1 trains the memory tokenizer once on the five memory tasks of
# the same mix (GroceryCheckout held out as the task unseen in stage 1; the three ManiSkill tasks need no memory).
tasks: [PutBackBlock-v1, ClickButtons-v1, ClickButtonsHard-v1, SwapBlocks-v1, ObserveAndPickup-v1,
        GroceryCheckout-v1, PickCube-v1, PushCube-v1, StackCube-v1]
collect: {episodes: 100, image_size: 64, workers: 2, noise_std: 0.05, expert_labels: true}
common: [data.batch_size=32, run.log_every=50, run.checkpoint_every=500, memory.update_every=8,
         run.threads=2, data.target=expert]
stages:
  0: [model.image_size=64, model.patch_size=16, model.layout_token=true, optim.steps=80000,
      optim.warmup_steps=500, stage.scene_weight=1, model.scene_token=true]
  1: [optim.steps=3000, data.window=3, "data.exclude_tasks=[GroceryCheckout-v1, PickCube-v1, PushCube-v1, StackCube-v1]"]
  2: [optim.steps=1500, memory.capacity=16]
