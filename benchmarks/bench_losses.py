"""Training steps/s of the stage 0/1/2 losses with the CPU-default model (AdamW, synthetic batch).

    python -m benchmarks.bench_losses [--batch 32] [--threads 2] [--steps 10] [--window 4]
                                             [--capacity 16] [--head flow] [--json out.json]

Stage 1 tokenizes first frame + ``window`` recent frames + current frame per
sample inside the step; stage 2 reads ``capacity`` cached q̂ slots. Prints
parameter counts, steps/s per loss, and ratios to stage 0 measured in this run.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from tensordict import TensorDict

from nativemem_rl.model.config import NativeMemConfig
from nativemem_rl.model.language import Vocabulary
from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
from nativemem_rl.model.policy import NativeMemPolicy
from nativemem_rl.train.losses import ActionLoss, Stage1MemoryLoss, Stage2FinetuneLoss


def count(params) -> int:
    return sum(p.numel() for p in params)


def batch(cfg: NativeMemConfig, vocab: Vocabulary, n: int, frames: int, capacity: int) -> TensorDict:
    size, views = cfg.image_size, len(cfg.views)
    history = torch.randint(0, 256, (n, frames, views, 3, size, size), dtype=torch.uint8)
    td = TensorDict({
        "observation": {"image": history[:, -1, 0], "wrist_image": history[:, -1, 1],
                        "state": torch.randn(n, cfg.state_dim)},
        ("language", "tokens"): vocab.encode_batch(["press the red button then the blue one"] * n, cfg.max_words),
        ("vla_action", "chunk"): torch.rand(n, cfg.chunk_size, cfg.action_dim) * 2 - 1,
        "action_is_pad": torch.zeros(n, cfg.chunk_size, dtype=torch.bool),
        ("history", "images"): history, ("history", "mask"): torch.ones(n, frames, dtype=torch.bool),
        ("history", "step"): torch.arange(frames).expand(n, frames) * 4,
        ("memory", "tokens"): torch.randn(n, capacity, views, cfg.vision_width),
        ("memory", "mask"): torch.ones(n, capacity, dtype=torch.bool),
        ("memory", "step"): torch.arange(capacity).expand(n, capacity) * 4,
    }, batch_size=[n])
    return td


def steps_per_second(loss, td, steps: int) -> tuple[float, float]:
    optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=1e-4)

    def step():
        value = loss(td)["loss_action"]
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
        return value.item()

    step()  # warm-up
    start = time.perf_counter()
    for _ in range(steps):
        last = step()
    return steps / (time.perf_counter() - start), last


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--window", type=int, default=4, help="stage-1 recent frames besides first and current")
    parser.add_argument("--capacity", type=int, default=16, help="stage-2 memory slots (x views tokens)")
    parser.add_argument("--head", default="flow", choices=["flow", "l1"])
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = NativeMemConfig(action_head=args.head)
    vocab = Vocabulary.from_instructions(["press the red button then the blue one", "put the block back"])
    policy = NativeMemPolicy(cfg, vocab)
    tokenizer = MemoryTokenizer.from_policy(policy)
    groups = policy.parameter_groups()
    params = {"vision_encoder": count(p for _, p in groups["vision"]),
              "vla_backbone": count(p for _, p in groups["backbone"]),
              "action_head": count(p for _, p in groups["head"]),
              "memory_branch_w_b": count(p for _, p in groups["memory"]),
              "policy_total": count(policy.parameters()), "memory_tokenizer": count(tokenizer.parameters())}
    frames = args.window + 2
    td = batch(cfg, vocab, args.batch, frames, args.capacity)
    tokens_per_view = cfg.tokens_per_view
    seq0 = len(cfg.views) * tokens_per_view + cfg.max_words + 1
    results = {}
    for name, make, memory_tokens in [
        ("stage0 ActionLoss", lambda: ActionLoss(policy), 0),
        ("stage1 Stage1MemoryLoss", lambda: Stage1MemoryLoss(policy, tokenizer), 1 + frames * len(cfg.views)),
        ("stage2 Stage2FinetuneLoss", lambda: Stage2FinetuneLoss(policy, tokenizer),
         1 + args.capacity * len(cfg.views)),
    ]:
        rate, last = steps_per_second(make(), td, args.steps)
        results[name] = {"steps_per_s": rate, "backbone_tokens": seq0 + memory_tokens, "loss": last}
    base = results["stage0 ActionLoss"]["steps_per_s"]
    print(f"parameters: {json.dumps(params)}")
    print(f"batch {args.batch}, {args.threads} threads, head {args.head}, load average {os.getloadavg()[0]:.2f}")
    print("| loss | backbone tokens | steps/s | ratio to stage 0 |\n|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {r['backbone_tokens']} | {r['steps_per_s']:.2f} | {r['steps_per_s'] / base:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"parameters": params, "args": vars(args), "results": results,
                       "load_average": os.getloadavg()[0]}, f, indent=2)


if __name__ == "__main__":
    main()
