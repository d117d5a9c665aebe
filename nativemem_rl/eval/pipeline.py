"""The whole method on one task: collect -> dataset cache -> stage 0 -> stage 1 -> q̂ cache -> stage 2.

Each step is skipped when its output is already there and valid: episodes
(``collect(resume=True)`` completes a partial set), the dataset cache (rebuilt
only when an episode file changed), a stage's ``out/stageN/model`` checkpoint
marked complete, and the token cache tagged with the stage 1 tokenizer's hash.
An interrupted stage resumes from its newest checkpoint.

Stage configs are ``configs/train/stage{0,1,2}.yaml`` with the preset's
``key=value`` overrides on top (then the caller's), so the YAML files stay the
single description of a stage. Presets:

- ``tiny``: 3 episodes at 32x32, a ~90 k-parameter model, a few dozen steps per
  stage (a smoke run of every piece; a minute or two on 2 cores).
- ``cpu-small``: 64 episodes at 64x64 of the expert with DART noise (std 0.05 on its motion: 0.1 already broke 1 of 4 PutBackBlock episodes, 0.2 all; the
  clean expert action of every visited state is stored and is what every stage imitates:
  ``data.target=expert``; clean demonstrations alone gave 0/10 closed-loop successes on
  PutBackBlock although the policy matched the expert to 0.05 on the expert's own states), the default model (16x16 patches, width
  128) plus one layout token per view (``model.layout_token``: a from-scratch ViT took ~1000 steps before its
  first action depended on where the block lies at all) at batch 32 and 1 thread; measured here 3.6 / 2.0 / 3.6 steps/s for
  stages 0 / 1 / 2 with the machine to itself, so 4000 / 1000 / 1500 steps take about 19 / 8 / 7
  minutes. Two tasks trained side by side ran at ~2.9 / ~1 / ~2 steps/s (stage 1 was cut from 2000
  to 1000 steps for that reason; its loss was flat after the first few hundred steps before).
- ``full``: 200 episodes, 8x8 patches (64 tokens per view), memory every 4 steps with 48 slots,
  30k / 15k / 20k steps at batch 128: sized for one GPU (training uses CUDA when available). Not
  run here: this machine has no GPU and none was lent.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from ..train.config import load_train_config

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "train"

TINY_MODEL = ["model.image_size=32", "model.patch_size=16", "model.vision_width=32", "model.vision_depth=1",
              "model.vision_heads=2", "model.width=32", "model.depth=2", "model.heads=2", "model.head_depth=1",
              "model.chunk_size=4", "model.mlp_ratio=2.0"]

PRESETS = {
    "tiny": {
        "collect": {"episodes": 3, "image_size": 32, "workers": 1, "noise_std": 0.05, "expert_labels": True},
        "common": ["data.batch_size=8", "run.log_every=5", "run.checkpoint_every=10", "memory.update_every=4",
                   "optim.warmup_steps=5", "optim.lr=3e-3", "run.threads=1", "data.target=expert"],
        "stages": {0: TINY_MODEL + ["optim.steps=40"], 1: ["optim.steps=20", "data.window=2"],
                   2: ["optim.steps=20", "memory.capacity=6"]},
    },
    "cpu-small": {
        "collect": {"episodes": 64, "image_size": 64, "workers": 2, "noise_std": 0.05, "expert_labels": True},
        "common": ["data.batch_size=32", "run.log_every=20", "run.checkpoint_every=250", "memory.update_every=8",
                   "run.threads=1", "data.target=expert"],  # 2 threads ran ~7x slower on the loaded 2-core machine
        "stages": {0: ["model.image_size=64", "model.patch_size=16", "model.layout_token=true", "optim.steps=4000"],
                   1: ["optim.steps=1000", "data.window=3"],
                   2: ["optim.steps=1500", "memory.capacity=16"]},
    },
    "full": {  # for a GPU machine (run.device=auto picks CUDA); not run on this CPU-only machine
        "collect": {"episodes": 200, "image_size": 64, "workers": 8, "noise_std": 0.05, "expert_labels": True},
        # tasks that need more demonstrations than the preset's: ClickButtons' binding of the instructed colours
        # to the buttons took 1,024 even from privileged state (docs/RESULTS.md, "ClickButtons without vision")
        "task_episodes": {"ClickButtons-v1": 1024},
        "common": ["data.batch_size=128", "run.log_every=50", "run.checkpoint_every=1000", "memory.update_every=4",
                   "run.threads=4", "data.target=expert"],
        "stages": {0: ["model.image_size=64", "model.patch_size=8", "optim.steps=30000"],
                   1: ["optim.steps=15000", "data.window=6"],
                   2: ["optim.steps=20000", "memory.capacity=48"]},
    },
}


# Ablation rows (paper Table 4): each changes stages 1-2 only and shares the demos, cache and stage 0 of
# the plain run; its stages live in out/variants/<name>/. "memory-free VLA" needs no variant: it is the
# stage 0 model itself. Stage overrides come after the preset's.
VARIANTS = {
    "nativemem": {},
    "no-stage1": {"skip_stage1": True},                          # mean-pooled encoder features as memory
    "unfrozen-vla": {1: ["stage.train_vla=true"]},               # the VLA trains along in stage 1
    "sparse-0.5hz": {1: ["memory.update_every=40"], 2: ["memory.update_every=40"]},  # 20 Hz control / 40
    # short horizons: no pinned first frame, memory = the last N seconds at the preset's memory rate
    "short-2s": {"horizon_s": 2}, "short-4s": {"horizon_s": 4}, "short-6s": {"horizon_s": 6},
}
CONTROL_HZ = 20


def stage_root(out: Path, variant: str) -> Path:
    return out if variant == "nativemem" else out / "variants" / variant


def stage_config(stage: int, preset: str, out: Path, overrides=(), variant: str = "nativemem"):
    p = PRESETS[preset]
    path = CONFIG_DIR / f"stage{stage}.yaml"
    root = stage_root(out, variant) if stage else out
    base = [f"data.cache={out / 'cache'}", f"run.out={root / f'stage{stage}'}"]
    if stage:
        base.append(f"stage.init={(out if stage == 1 else root) / f'stage{stage - 1}' / 'model'}")
    cfg, raw = load_train_config(path if path.is_file() else None, base + p["common"] + p["stages"][stage]
                                 + VARIANTS[variant].get(stage, []) + list(overrides), base={"stage": {"stage": stage}})
    horizon = VARIANTS[variant].get("horizon_s")
    if horizon and stage:
        frames = max(2, math.ceil(horizon * CONTROL_HZ / cfg.memory.update_every))
        cfg.memory.pin_first = False
        cfg.memory.capacity = frames                                 # stage 2 (and evaluation) slots
        cfg.data.window = min(cfg.data.window, frames - 1)           # stage 1: recent frames + current
    return cfg, raw


def collect_settings(preset: str, out: Path, overrides=(), episodes: int | None = None,
                     task: str | None = None) -> dict:
    """The preset's collection for ``task``, rendered at the stage 0 model's image size (``model.image_size=...``
    sets both); the number of demonstrations is ``episodes`` if given (``CollectConfig`` validates it), else the
    preset's for that task (``task_episodes``), else the preset's."""
    p = PRESETS[preset]
    settings = {**p["collect"], "image_size": stage_config(0, preset, out, overrides)[0].model.image_size}
    if episodes is None:
        episodes = p.get("task_episodes", {}).get(task, settings["episodes"])
    return {**settings, "episodes": episodes}


def write_untrained_stage1(cfg) -> Path:
    """The "w/o stage 1" row: stage 0's VLA + a mean-pooling tokenizer over a copy of its encoder, untrained."""
    from ..model.checkpoint import load_checkpoint, save_checkpoint
    from ..model.memory_tokenizer import MemoryTokenizer
    from ..train.checkpointing import MODEL_DIR

    policy, _, _ = load_checkpoint(cfg.stage.init)
    tokenizer = MemoryTokenizer.from_policy(policy, pool="mean")
    policy.init_memory_projection()
    folder = Path(cfg.run.out) / MODEL_DIR
    save_checkpoint(folder, policy, tokenizer, extra={"train_config": cfg.to_dict(), "stage": 1, "step": 0,
                                                      "total_steps": 0, "complete": True, "untrained": True})
    (Path(cfg.run.out) / "result.json").write_text(json.dumps({"stage": 1, "steps": 0, "model": str(folder)}))
    return folder


def run_pipeline(task: str, preset: str, out: str | Path, *, progress: bool = True, overrides=(),
                 variant: str = "nativemem", episodes: int | None = None) -> dict:
    """-> a report dict (also written to ``<stages>/pipeline.json`` and ``.md``; see ``VARIANTS``)."""
    from ..collectors.collect import CollectConfig, collect
    from ..collectors.dataset import build_cache
    from ..train.checkpointing import completed_model
    from ..train.token_cache import write_token_cache
    from ..train.trainer import train

    if preset not in PRESETS:
        raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if variant not in VARIANTS:
        raise ValueError(f"--variant must be one of {sorted(VARIANTS)}, got {variant!r}")
    out = Path(out)
    root = stage_root(out, variant)
    out.mkdir(parents=True, exist_ok=True)
    steps, began = [], time.perf_counter()

    def record(name, skipped, t0, **info):
        steps.append({"step": name, "skipped": skipped, "seconds": round(time.perf_counter() - t0, 2), **info})
        print(f"[pipeline] {name}: {'already done' if skipped else 'done'} in {steps[-1]['seconds']:.1f} s")

    t0 = time.perf_counter()
    c = collect_settings(preset, out, overrides, episodes, task)
    result = collect(CollectConfig(task=task, out=str(out / "demos"), obs_mode="rgb", resume=True, progress=progress,
                                   **c))
    record("collect", not result.written, t0, episodes=c["episodes"], written=len(result.written),
           successes=result.successes)
    t0 = time.perf_counter()
    built = build_cache(out / "demos", out / "cache")
    record("dataset", not built.rebuilt, t0, rows=built.steps, read=built.read, reused=built.reused)

    for stage in (0, 1, 2):
        if stage == 2:
            t0 = time.perf_counter()
            cached = write_token_cache(root / "stage1" / "model", out / "cache", progress=progress)
            record("cache-tokens", not cached["computed"], t0, path=cached["path"],
                   tokenizer_hash=cached["tokenizer_hash"], computed_rows=cached["computed_rows"],
                   reused_rows=cached["reused_rows"])
        t0 = time.perf_counter()
        extra = []
        if stage == 1 and task.split("-v")[0] == "GroceryCheckout":
            extra = ["data.exclude_tasks=[]"]  # a GroceryCheckout-only run has nothing else to learn from
        cfg, raw = stage_config(stage, preset, out, extra + list(overrides), variant)
        cfg.run.progress = progress
        done = completed_model(cfg.run.out)
        if stage == 1 and VARIANTS[variant].get("skip_stage1") and not done:
            write_untrained_stage1(cfg)
            record("stage1 (skipped: mean-pool tokenizer)", False, t0, steps=0)
            continue
        r = train(cfg, given_model=raw.get("model")) if not done else json.loads(
            (Path(cfg.run.out) / "result.json").read_text())
        record(f"stage{stage}", bool(done), t0, steps=r.get("steps"), steps_per_s=r.get("steps_per_s"),
               loss_first=r.get("loss_first"), loss_last=r.get("loss_last"), model=r.get("model"))

    report = {"task": task, "preset": preset, "variant": variant, "out": str(out),
              "seconds": round(time.perf_counter() - began, 1), "steps": steps, "model": str(root / "stage2" / "model")}
    (root / "pipeline.json").write_text(json.dumps(report, indent=2))
    lines = [f"# pipeline {task} ({preset}, {variant})", "", "| step | skipped | seconds | steps/s | loss first -> last |",
             "|---|---|---|---|---|"]
    for s in steps:
        loss = (f"{s['loss_first']:.3f} -> {s['loss_last']:.3f}" if s.get("loss_last") is not None else "")
        lines.append(f"| {s['step']} | {s['skipped']} | {s['seconds']} | {s.get('steps_per_s') or ''} | {loss} |")
    lines.append(f"\ntotal {report['seconds']} s; final model {report['model']}")
    (root / "pipeline.md").write_text("\n".join(lines) + "\n")
    return report


__all__ = ["PRESETS", "VARIANTS", "collect_settings", "run_pipeline", "stage_config"]
