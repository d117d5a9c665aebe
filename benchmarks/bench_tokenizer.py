#!/usr/bin/env python
"""Memory-tokenizer cost: one memory update vs one vision-encoder forward, and the update rate next to the policy.

    python -m benchmarks.bench_tokenizer [--quick] [--device cpu|cuda] [--threads 1]
                                                [--seconds 10] [--json out.json]

CPU-default model (64x64, 2 views, 16 patches per view). Timed interleaved, call by call:
  update       ``MemoryTokenizer`` on the current frame of both views (q_mem + 16 patches each)
  step         the whole ``MemoryTokens`` transform step: that forward + the ring-buffer write,
               on a queue of 200 and of 5000 slots (the step copies the queue)
  vision       the VLA's own vision encoder on both views (what every chunk prediction runs)
  chunk        one NativeMEM action chunk with 200 frames in memory
Then the sustainable rate: the policy predicting chunks flat out in one process and
the tokenizer updating flat out in another, one thread each, started together;
each process's calls/s alone (same run, same processes) and side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm import tqdm

from nativemem_rl.memory.tokens import MemoryTokens
from nativemem_rl.tools import bench

HISTORY = 200


def load_latency():
    return bench.load_benchmark("latency")


def transform_inputs(policy, tokenizer, capacity: int, device: str):
    """(MemoryTokens, td, next_td) with a queue of ``capacity`` slots, about half full."""
    lat = load_latency()
    transform = MemoryTokens(tokenizer, capacity=capacity, update_every=1)
    obs = lat.observation(policy, device)
    td = lat.native_input(policy, capacity // 2, device, capacity=capacity)
    td.set(("memory", "clock"), torch.full((1, 1), capacity // 2, dtype=torch.long, device=device))
    return transform, td, obs


def memory_step(transform, td, obs):
    with torch.no_grad():
        return transform._step(td, obs.clone())


# -- side-by-side worker (one process per role) -------------------------------------------------------------
def side_worker(role: str, seconds: float, device: str, threads: int) -> dict:
    torch.set_num_threads(threads)
    native, _, tokenizer = bench.default_models(device)
    lat = load_latency()
    if role == "policy":
        td = lat.native_input(native, HISTORY, device)

        def work():
            lat.call(native, td)
    else:
        transform, td, obs = transform_inputs(native, tokenizer, HISTORY, device)

        def work():
            memory_step(transform, td, obs)
    work()  # warm-up
    print("ready", flush=True)
    alone = run_for(work, seconds / 2, device)
    sys.stdin.readline()  # "go": both processes are warm and alone-measured
    together = run_for(work, seconds, device)
    return {"role": role, "alone": alone, "together": together}


def run_for(work, seconds: float, device: str) -> dict:
    times, start = [], time.perf_counter()
    while time.perf_counter() - start < seconds or len(times) < 3:
        times.append(bench.timed(work, device))
    elapsed = time.perf_counter() - start
    return {"calls": len(times), "seconds": round(elapsed, 2), "per_s": round(len(times) / elapsed, 2),
            **bench.summary_ms(times)}


def side_by_side(seconds: float, device: str, threads: int) -> dict:
    """Alone first in both processes at once would not be alone: run the alone phases one after the other."""
    import subprocess

    script = Path(__file__)
    procs = {}
    for role in ("policy", "tokenizer"):
        procs[role] = subprocess.Popen([*bench.module_command(script), "--side-worker", role, "--seconds",
                                        str(seconds), "--threads", str(threads), "--device", device],
                                       stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=bench.CHECKOUT)
        if procs[role].stdout.readline().strip() != "ready":  # alone phase runs right after "ready"
            raise RuntimeError(f"side worker {role} did not start")
        time.sleep(seconds / 2 + 0.5)  # let its alone phase finish before the next process starts working
    for proc in procs.values():
        proc.stdin.write("go\n")
        proc.stdin.flush()
    out = {}
    for role, proc in procs.items():
        stdout, _ = proc.communicate(timeout=600 + 4 * seconds)
        if proc.returncode:
            raise RuntimeError(f"side worker {role} failed ({proc.returncode})")
        out[role] = json.loads(stdout.strip().splitlines()[-1])
    return out


# -- the benchmark ------------------------------------------------------------------------------------------
def run(args) -> dict:
    device, quick = args.device, args.quick
    torch.set_num_threads(args.threads)
    reps = args.reps or (10 if quick else 50)
    seconds = args.seconds or (2.0 if quick else 10.0)
    native, _, tokenizer = bench.default_models(device)
    lat = load_latency()
    cfg = native.config
    views = torch.stack([lat.observation(native, device).get(("observation", v))[0] for v in cfg.views])  # [V,3,H,W]
    chunk_td = lat.native_input(native, HISTORY, device)
    step200 = transform_inputs(native, tokenizer, HISTORY, device)
    step5000 = transform_inputs(native, tokenizer, 5000, device)

    def update():
        with torch.no_grad():
            return tokenizer(views)

    def vision():
        with torch.no_grad():
            return native.vision(views)

    variants = {"update": update, "step_queue_200": lambda: memory_step(*step200),
                "step_queue_5000": lambda: memory_step(*step5000), "vision": vision,
                f"chunk_T{HISTORY}": lambda: lat.call(native, chunk_td)}
    times = {name: [] for name in variants}
    for fn in variants.values():
        fn()  # warm-up
    for _ in tqdm(range(reps), desc="tokenizer", disable=not args.progress):
        for name, fn in variants.items():
            times[name].append(bench.timed(fn, device))
    costs = {name: bench.summary_ms(t) for name, t in times.items()}
    ratio = costs["update"]["median_ms"] / costs["vision"]["median_ms"]
    result = {"benchmark": "tokenizer", "machine": bench.machine(device), "views": len(cfg.views),
              "tokens_per_view": cfg.tokens_per_view, "costs": costs, "update_over_vision": round(ratio, 3),
              "history_frames": HISTORY}
    if not args.no_side:
        if device.startswith("cuda"):
            result["side_by_side"] = None  # one GPU: the two processes would share it; not measured here
        else:
            side = side_by_side(seconds, device, args.threads)
            result["side_by_side"] = side
            result["sustainable_updates_per_s"] = side["tokenizer"]["together"]["per_s"]
            result["policy_chunks_per_s_beside_it"] = side["policy"]["together"]["per_s"]
    result["load_average_end"] = bench.machine(device)["load_average_1min"]
    return result


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}")
    print("| work | median ms | p95 ms |\n|---|---|---|")
    for name, c in result["costs"].items():
        print(f"| {name} | {c['median_ms']:.2f} | {c['p95_ms']:.2f} |")
    print(f"one memory update (all views) / one vision-encoder forward: {result['update_over_vision']:.2f}")
    side = result.get("side_by_side")
    if side:
        for role in ("policy", "tokenizer"):
            print(f"{role}: {side[role]['alone']['per_s']} calls/s alone, {side[role]['together']['per_s']} "
                  "side by side")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--reps", type=int, help="timed calls per variant (default 50, quick 10)")
    p.add_argument("--seconds", type=float, help="side-by-side run length (default 10, quick 2)")
    p.add_argument("--no-side", action="store_true", help="skip the two-process side-by-side run")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json")
    p.add_argument("--side-worker", choices=["policy", "tokenizer"], help=argparse.SUPPRESS)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.side_worker:
        print(json.dumps(side_worker(args.side_worker, args.seconds or 2.0, args.device, args.threads)))
        return 0
    return bench.report(run(args), "bench_tokenizer.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
