#!/usr/bin/env python
"""Action-chunk latency and peak memory vs history length T: NativeMEM against a dense-history model.

    python -m benchmarks.bench_latency [--quick] [--device cpu|cuda] [--threads 1]
                                              [--lengths 0,25,...] [--json out.json]

Both models are the CPU-default ``NativeMemConfig()`` (64x64, 2 views, 16 patch
tokens per view) with the same weights; a history of T frames x 2 views is
  NativeMEM  1 + 2T memory tokens (one q̂ per frame-view, ``("memory", ...)`` keys)
  dense      1 + 32T tokens (every patch token, ``DenseHistoryPolicy``; the patch
             tokens are given precomputed, its best case)
on top of the 57 observation + prompt tokens. One call = ``policy(td)``: the
current views through the ViT, the backbone, 10 flow-matching Euler steps.
The two models (sharing one set of parameter tensors) are timed interleaved,
call by call in a shuffled order each round, so machine load hits both alike. A dense T whose predicted call time (quadratic in its
sequence from the last measured T) is over ``--dense-max-call-s`` is skipped
with the reason. Also timed: NativeMEM reading a preallocated queue of
``max(T)`` slots with T filled, the layout ``MemoryTokens`` keeps online.
Peak memory: one call per T in a fresh worker process per model
(``nativemem_rl.tools.bench.PeakMemory``).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm import tqdm

from nativemem_rl.tools import bench

FULL_LENGTHS = (0, 25, 50, 100, 200, 500, 1000, 2000, 5000)
QUICK_LENGTHS = (0, 25, 100)
DIAGNOSE = (0, 200)  # T at which the backbone alone and the chunk without K/V reuse are timed too
UPDATE_EVERY = 4  # control steps between memory frames (only the step encoding sees it)


def observation(policy, device: str) -> TensorDict:
    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    size = cfg.image_size
    td = TensorDict({"observation": {"state": torch.randn(1, cfg.state_dim, generator=g)},
                     ("language", "tokens"): policy.tokenize([bench.INSTRUCTION])}, batch_size=[1])
    for view in cfg.views:
        td.set(("observation", view), torch.randint(0, 256, (1, 3, size, size), dtype=torch.uint8, generator=g))
    return td.to(device)


def native_input(policy, T: int, device: str, capacity: int | None = None) -> TensorDict:
    """Current observation + a queue of ``capacity`` (default T) slots holding T frames."""
    td = observation(policy, device)
    if T == 0 and capacity is None:
        return td
    cfg, slots = policy.config, capacity or T
    tokens = torch.zeros(1, slots, len(cfg.views), cfg.vision_width)
    tokens[:, :T] = torch.randn(1, T, len(cfg.views), cfg.vision_width, generator=torch.Generator().manual_seed(1))
    mask = torch.zeros(1, slots, dtype=torch.bool)
    mask[:, :T] = True
    step = torch.zeros(1, slots, dtype=torch.long)
    step[:, :T] = torch.arange(T) * UPDATE_EVERY
    td.update({("memory", "tokens"): tokens.to(device), ("memory", "mask"): mask.to(device),
               ("memory", "step"): step.to(device)})
    return td


def dense_input(policy, T: int, device: str) -> TensorDict:
    td = observation(policy, device)
    if T == 0:
        return td
    cfg = policy.config
    patches = torch.randn(1, T, len(cfg.views), cfg.tokens_per_view, cfg.vision_width,
                          generator=torch.Generator().manual_seed(2))
    td.update({("history", "patches"): patches.to(device),
               ("history", "mask"): torch.ones(1, T, dtype=torch.bool, device=device),
               ("history", "step"): (torch.arange(T, device=device) * UPDATE_EVERY)[None]})
    return td


def sequence_length(policy, T: int, dense: bool) -> int:
    cfg = policy.config
    base = len(cfg.views) * cfg.tokens_per_view + cfg.max_words + 1
    per_frame = len(cfg.views) * (cfg.tokens_per_view if dense else 1)
    return base + (1 + per_frame * T if T else 0)


def backbone_flops(policy, tokens: int) -> float:
    """Multiply-adds x 2 of the backbone over ``tokens``: projections and MLP per token, attention per pair."""
    cfg = policy.config
    per_token = 2 * (4 * cfg.width ** 2 + 2 * cfg.mlp_ratio * cfg.width ** 2)
    return cfg.depth * (tokens * per_token + tokens ** 2 * 4 * cfg.width)


def call(policy, td):
    with torch.no_grad():
        return policy(td.clone())


def backbone_only(policy, td):
    """Vision encoder + backbone over [obs, prompt, memory], no action head."""
    with torch.no_grad():
        images, state, words, _ = policy.read_observation(td)
        return policy.encode(images, state, words, policy.read_memory(td))


def without_kv_reuse(policy, td):
    """The chunk as ``sample_chunk`` computed it before ``reuse_context_kv``: K/V of the context every Euler step."""
    with torch.no_grad():
        images, state, words, _ = policy.read_observation(td)
        context, valid = policy.encode(images, state, words, policy.read_memory(td))
        return policy.head.sample(context, valid)


# -- peak memory worker (fresh process per model) -----------------------------------------------------------
def memory_worker(model: str, lengths: list[int], device: str, threads: int) -> dict:
    torch.set_num_threads(threads)
    native, dense, _ = bench.default_models(device)
    policy = native if model == "native" else dense
    make = native_input if model == "native" else dense_input
    out = {}
    for T in lengths:
        td = make(policy, T, device)
        with bench.PeakMemory(device) as peak:
            call(policy, td)
        out[str(T)] = {"peak_mb": peak.peak_mb, "extra_mb": peak.extra_mb}
        del td
    return {"model": model, "method": peak.method if lengths else None, "memory": out}


# -- the benchmark ------------------------------------------------------------------------------------------
def run(args) -> dict:
    device, quick = args.device, args.quick
    torch.set_num_threads(args.threads)
    lengths = sorted(int(x) for x in args.lengths.split(",")) if args.lengths else list(
        QUICK_LENGTHS if quick else FULL_LENGTHS)
    reps, budget = (args.reps or (5 if quick else 20)), (args.budget_s or (2.0 if quick else 12.0))
    max_dense = args.dense_max_call_s or (2.0 if quick else 25.0)
    native, dense, _ = bench.default_models(device)
    capacity = max(lengths)
    info = bench.machine(device)
    rows, last_dense = [], None
    shuffle = random.Random(0)
    bar = tqdm(lengths, desc="latency", unit="T", disable=not args.progress)
    for T in bar:
        bar.set_postfix(T=T)
        row = {"T": T, "native_tokens": sequence_length(native, T, False),
               "dense_tokens": sequence_length(dense, T, True)}
        variants = {"native": (native, native_input(native, T, device))}
        if T < capacity:
            variants["native_queue"] = (native, native_input(native, T, device, capacity=capacity))
        if T in DIAGNOSE:  # where the time goes, and what the K/V reuse saves
            td = variants["native"][1]
            variants["native_backbone"] = (native, td, backbone_only)
            variants["native_no_kv_reuse"] = (native, td, without_kv_reuse)
        skip = None
        if last_dense is not None and last_dense[0] >= 0.2:  # compute-bound by now: scale by backbone FLOPs
            t_prev, s_prev = last_dense
            predicted = t_prev * backbone_flops(native, row["dense_tokens"]) / backbone_flops(native, s_prev)
            if predicted > max_dense:
                skip = (f"skipped (predicted {predicted:.0f} s per call from its {row['dense_tokens']} tokens, "
                        f"> {max_dense:.0f} s limit)")
        if skip is None:
            variants["dense"] = (dense, dense_input(dense, T, device))
        times = {name: [] for name in variants}
        planned = {}
        for name, (policy, td, *fn) in variants.items():  # warm-up call; a slow one (> 1 s) counts as a sample
            fn = fn[0] if fn else call
            first = bench.timed(lambda: fn(policy, td), device)
            if first > 1.0:
                times[name].append(first)
            planned[name] = max(3, min(reps, int(budget / max(first, 1e-6))))
        order = list(variants)
        for i in range(max(planned.values())):  # interleaved, call by call, in a new order each round
            shuffle.shuffle(order)
            for name in order:
                policy, td, *fn = variants[name]
                fn = fn[0] if fn else call
                if len(times[name]) < planned[name]:
                    times[name].append(bench.timed(lambda: fn(policy, td), device))
        for name in variants:
            row[name] = bench.summary_ms(times[name])
        if skip:
            row["dense"] = {"skipped": skip}
        else:
            last_dense = (row["dense"]["median_ms"] / 1e3, row["dense_tokens"])
        rows.append(row)
        del variants
    # peak memory: fresh worker processes, after the timing (nothing else of ours runs meanwhile)
    measured_dense = [r["T"] for r in rows if "median_ms" in r["dense"]]
    method = None
    if not args.no_memory:
        for model, ts in (("native", lengths), ("dense", measured_dense)):
            if device.startswith("cuda"):
                res = memory_worker(model, ts, device, args.threads)
            else:
                res = bench.worker(Path(__file__), ["--memory-worker", model, "--lengths", ",".join(map(str, ts)),
                                                    "--threads", str(args.threads), "--device", device],
                                   timeout=1800)
            method = res["method"] or method
            for r in rows:
                if str(r["T"]) in res["memory"] and "median_ms" in r[model]:
                    r[model].update(res["memory"][str(r["T"])])
    by_t = {r["T"]: r for r in rows}
    result = {"benchmark": "latency", "machine": info, "lengths": lengths, "capacity": capacity,
              "update_every": UPDATE_EVERY, "memory_method": method, "rows": rows,
              "load_average_end": bench.machine(device)["load_average_1min"]}
    targets = []
    if 0 in by_t and 200 in by_t:
        ratio = by_t[200]["native"]["median_ms"] / by_t[0]["native"]["median_ms"]
        targets.append({"name": "NativeMEM latency T=200 / T=0", "value": round(ratio, 2), "target": "<= 1.5",
                        "met": ratio <= 1.5})
        if "median_ms" in by_t[200]["dense"]:
            speedup = by_t[200]["dense"]["median_ms"] / by_t[200]["native"]["median_ms"]
            targets.append({"name": "dense / NativeMEM latency at T=200", "value": round(speedup, 1),
                            "target": ">= 10", "met": speedup >= 10})
    if 5000 in by_t and "peak_mb" in by_t[5000]["native"]:
        peak = by_t[5000]["native"]["peak_mb"]
        targets.append({"name": "NativeMEM peak memory at T=5000 (MB)", "value": peak, "target": "<= 8192",
                        "met": peak <= 8192})
    result["targets"] = targets
    return result


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}")
    print("| T | NativeMEM tokens | NativeMEM median / p95 ms | queue of "
          f"{result['capacity']} ms | dense tokens | dense median / p95 ms | dense / NativeMEM | "
          "NativeMEM peak MB | dense peak MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in result["rows"]:
        n, d = r["native"], r["dense"]
        q = r.get("native_queue", {}).get("median_ms", "-")
        dense = f"{d['median_ms']:.1f} / {d['p95_ms']:.1f}" if "median_ms" in d else d["skipped"]
        ratio = f"{d['median_ms'] / n['median_ms']:.1f}" if "median_ms" in d else "-"
        print(f"| {r['T']} | {r['native_tokens']} | {n['median_ms']:.1f} / {n['p95_ms']:.1f} | {q} | "
              f"{r['dense_tokens']} | {dense} | {ratio} | {n.get('peak_mb', '-')} | {d.get('peak_mb', '-')} |")
    for t in result["targets"]:
        print(f"target {t['name']}: {t['value']} (want {t['target']}) -> {'met' if t['met'] else 'MISSED'}")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help=f"T in {QUICK_LENGTHS}, few repetitions")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: the machine is shared)")
    p.add_argument("--lengths", help=f"comma-separated T (default {','.join(map(str, FULL_LENGTHS))})")
    p.add_argument("--reps", type=int, help="timed calls per model and T (default 20, quick 5)")
    p.add_argument("--budget-s", type=float, help="time budget per model and T; at least 3 calls (default 12)")
    p.add_argument("--dense-max-call-s", type=float, help="skip a dense T predicted slower than this (default 25)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory workers")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json", help="write the result here")
    p.add_argument("--memory-worker", choices=["native", "dense"], help=argparse.SUPPRESS)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.memory_worker:
        lengths = [int(x) for x in args.lengths.split(",") if x]
        print(json.dumps(memory_worker(args.memory_worker, lengths, args.device, args.threads)))
        return 0
    return bench.report(run(args), "bench_latency.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
