#!/usr/bin/env python
"""Training throughput: stage 2 with cached q̂ vs re-encoding the history every step; stage 1 vs window.

    python -m benchmarks.bench_train [--quick] [--device cpu|cuda] [--threads 1] [--batch 32]
                                            [--capacities 16,64,256] [--windows 1,2,4,8,16] [--json out.json]

CPU-default model, AdamW, synthetic dataset rows (uint8 frames of both views,
and a q̂ cache of every row), batches assembled with ``nativemem_rl.train.batches``
exactly as the trainer does, so a step = batch assembly + forward + backward +
optimizer step:
  stage 2, cached      ``Stage2FinetuneLoss`` reading ``capacity`` cached q̂ slots per sample
  stage 2, re-encoded  the same loss given the history frames instead: the frozen
                       tokenizer encodes B x capacity x 2 frame-views inside every step
  stage 1              ``Stage1MemoryLoss``: first frame + ``window`` recent + current frame,
                       tokenized with gradients
Cached and re-encoded steps alternate, so load hits both alike; steps/s = steps / their summed time.
"""

from __future__ import annotations

import argparse
import sys

import torch
from tensordict import TensorDict
from tqdm import tqdm

from nativemem_rl.tools import bench
from nativemem_rl.train.batches import cached_memory, history_frames, history_steps
from nativemem_rl.train.losses import Stage1MemoryLoss, Stage2FinetuneLoss

ROWS = 512  # plus room for the longest history
EVERY = 4  # memory.update_every of the stage configs


def synthetic_rows(cfg, rows: int):
    g = torch.Generator().manual_seed(0)
    size = cfg.image_size
    data = TensorDict({("observation", v): torch.randint(0, 256, (rows, 3, size, size), dtype=torch.uint8,
                                                         generator=g) for v in cfg.views}, batch_size=[rows])
    data.set("step", torch.arange(rows))
    data.set(("observation", "state"), torch.randn(rows, cfg.state_dim, generator=g))
    cache = torch.randn(rows, len(cfg.views), cfg.vision_width, generator=g)
    return data, cache


def make_batch(policy, data, cache, batch: int, slots: int, memory: str, g: torch.Generator) -> TensorDict:
    """Rows at random ``index`` with ``slots`` history frames each (first frame + every EVERY-th before it)."""
    cfg = policy.config
    index = torch.randint(slots * EVERY, len(data), (batch,), generator=g)
    h_index = (index[:, None] - EVERY * torch.arange(slots - 1, -1, -1)[None]).clamp_min(0)
    h_index[:, 0] = 0  # the pinned first frame
    h_mask = torch.ones(batch, slots, dtype=torch.bool)
    views = [("observation", v) for v in cfg.views]
    td = TensorDict({("observation", "state"): data.get(("observation", "state"))[index],
                     ("language", "tokens"): policy.tokenize([bench.INSTRUCTION] * batch),
                     ("vla_action", "chunk"): torch.rand(batch, cfg.chunk_size, cfg.action_dim, generator=g) * 2 - 1,
                     "action_is_pad": torch.zeros(batch, cfg.chunk_size, dtype=torch.bool)}, batch_size=[batch])
    for view in views:
        td.set(view, data.get(view)[index])
    step = history_steps(data, h_index, h_mask)
    if memory == "cached":
        td.update({("memory", "tokens"): cached_memory(cache, h_index, h_mask), ("memory", "mask"): h_mask,
                   ("memory", "step"): step})
    else:  # frames: stage 1, and stage 2 re-encoding
        td.update({("history", "images"): history_frames(data, h_index, h_mask, views), ("history", "mask"): h_mask,
                   ("history", "step"): step})
    return td


class Stepper:
    def __init__(self, loss, policy, data, cache, batch, slots, memory, device, seed):
        self.loss, self.policy, self.data, self.cache = loss.train(), policy, data, cache
        self.batch, self.slots, self.memory, self.device = batch, slots, memory, device
        self.optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=1e-5)
        self.g = torch.Generator().manual_seed(seed)
        self.times: list[float] = []

    def step(self) -> float:
        td = make_batch(self.policy, self.data, self.cache, self.batch, self.slots, self.memory, self.g)
        value = self.loss(td.to(self.device))["loss_action"]
        self.optimizer.zero_grad()
        value.backward()
        self.optimizer.step()
        return value.item()

    def timed_step(self) -> None:
        self.times.append(bench.timed(self.step, self.device))

    def result(self) -> dict:
        total = sum(self.times)
        return {"steps": len(self.times), "seconds": round(total, 2), "steps_per_s": round(len(self.times) / total, 3)}


def run(args) -> dict:
    device, quick = args.device, args.quick
    torch.set_num_threads(args.threads)
    batch = args.batch or (8 if quick else 32)
    steps = args.steps or (2 if quick else 6)
    capacities = [int(x) for x in (args.capacities or ("16" if quick else "16,64,256")).split(",")]
    windows = [int(x) for x in (args.windows or ("1,4" if quick else "1,2,4,8,16")).split(",")]
    native, _, tokenizer = bench.default_models(device)
    data, cache = synthetic_rows(native.config, ROWS + EVERY * max(capacities + [w + 2 for w in windows]))
    stage2 = Stage2FinetuneLoss(native, tokenizer)
    jobs = [("stage2", c) for c in capacities] + [("stage1", w) for w in windows]
    bar = tqdm(total=len(capacities) * 2 * (steps + 1) + len(windows) * (steps + 1), desc="train",
               disable=not args.progress)
    out = {"stage2": [], "stage1": []}
    for kind, size in jobs:
        if kind == "stage2":
            cached = Stepper(stage2, native, data, cache, batch, size, "cached", device, 1)
            encoded = Stepper(stage2, native, data, cache, batch, size, "frames", device, 1)
            cached.step(), encoded.step()  # warm-up
            bar.update(2)
            for _ in range(steps):  # alternate, so load hits both alike
                cached.timed_step()
                encoded.timed_step()
                bar.update(2)
            c, e = cached.result(), encoded.result()
            out["stage2"].append({"capacity": size, "memory_tokens": 1 + size * len(native.config.views),
                                  "frame_views_encoded_per_step": batch * size * len(native.config.views),
                                  "cached": c, "reencoded": e,
                                  "speedup": round(c["steps_per_s"] / e["steps_per_s"], 2)})
        else:
            stage1 = Stage1MemoryLoss(native, tokenizer)
            frames = size + 2  # first + window + current
            s1 = Stepper(stage1, native, data, cache, batch, frames, "frames", device, 2)
            s1.step()
            bar.update(1)
            for _ in range(steps):
                s1.timed_step()
                bar.update(1)
            out["stage1"].append({"window": size, "frames": frames,
                                  "frame_views_tokenized_per_step": batch * frames * len(native.config.views),
                                  **s1.result()})
            # stage 1 froze the policy; stage 2 wants its own freezing back
            stage2 = Stage2FinetuneLoss(native, tokenizer)
    bar.close()
    result = {"benchmark": "train", "machine": bench.machine(device), "batch": batch, "steps": steps,
              **out, "load_average_end": bench.machine(device)["load_average_1min"]}
    first = out["stage2"][0] if out["stage2"] else None
    result["targets"] = [] if first is None else [
        {"name": f"stage 2 cached / re-encoded steps/s (capacity {first['capacity']})", "value": first["speedup"],
         "target": ">= 5", "met": first["speedup"] >= 5}]
    for row in out["stage2"][1:]:
        result["targets"].append({"name": f"stage 2 cached / re-encoded steps/s (capacity {row['capacity']})",
                                  "value": row["speedup"], "target": ">= 5", "met": row["speedup"] >= 5})
    return result


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}; batch {result['batch']}")
    print("| stage 2 capacity | memory tokens | cached steps/s | re-encoded steps/s | speed-up |\n|---|---|---|---|---|")
    for r in result["stage2"]:
        print(f"| {r['capacity']} | {r['memory_tokens']} | {r['cached']['steps_per_s']:.3f} | "
              f"{r['reencoded']['steps_per_s']:.3f} | {r['speedup']:.2f} |")
    print("| stage 1 window | frames per sample | steps/s |\n|---|---|---|")
    for r in result["stage1"]:
        print(f"| {r['window']} | {r['frames']} | {r['steps_per_s']:.3f} |")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, help="default 32 (quick 8)")
    p.add_argument("--steps", type=int, help="timed steps per variant (default 6, quick 2)")
    p.add_argument("--capacities", help="stage 2 memory slots (default 16,64,256; the stage 2 config uses 16)")
    p.add_argument("--windows", help="stage 1 windows (default 1,2,4,8,16)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return bench.report(run(args), "bench_train.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
