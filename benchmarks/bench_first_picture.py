#!/usr/bin/env python
"""Seconds to a process's first camera frame: SAPIEN's stock minimal shader against the one without its BRDF table.

    python -m benchmarks.bench_first_picture [--task PutBackBlock-v1] [--rounds 3] [--workers 1 2]

Each measurement is a fresh Python process (the table is made once per process,
so only a new process shows its cost) that builds the env, resets it (the first
picture) and takes 20 steps. Rounds alternate the two shaders, so load from
other processes falls on both alike. With ``--workers 2`` the env is a
``ParallelEnv`` of two worker processes, as collectors and evaluations use it.
Prints the median of each and the ratio, and writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

from nativemem_rl.tools import bench

SHADERS = {"stock minimal": "0", "without BRDF table": "1"}
CHILD = """
import json, sys, time
t0 = time.perf_counter()
from nativemem_rl.envs import make_env
t1 = time.perf_counter()
env = make_env(sys.argv[1], num_envs=int(sys.argv[2]), image_size=64, seed=0)
t2 = time.perf_counter()
td = env.reset()
t3 = time.perf_counter()
for _ in range(20):
    td = env.rand_step(td)
t4 = time.perf_counter()
env.close()
print(json.dumps(dict(import_s=t1 - t0, make_s=t2 - t1, reset_s=t3 - t2, steps_per_s=20 / (t4 - t3))))
"""


def measure(task: str, workers: int, lut_free: str) -> dict:
    from nativemem_rl.envs.rendering import LUT_FREE_SHADER_ENV

    env = {**os.environ, LUT_FREE_SHADER_ENV: lut_free}
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CHILD, task, str(workers)], env=env, check=True,
                         capture_output=True, text=True)
    row = json.loads(out.stdout.strip().splitlines()[-1])
    row["process_s"] = time.perf_counter() - start
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--rounds", type=int, default=3, help="measurements of each shader per worker count")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=Path("docs/bench_first_picture.json"))
    args = parser.parse_args(argv)
    if args.rounds < 1 or min(args.workers) < 1:
        parser.error("--rounds and --workers must be >= 1")
    runs = {(w, name): [] for w in args.workers for name in SHADERS}
    with tqdm(total=len(runs) * args.rounds, desc="processes") as bar:
        for _ in range(args.rounds):
            for w in args.workers:
                for name, flag in SHADERS.items():
                    runs[(w, name)].append(measure(args.task, w, flag))
                    bar.update()
    result = {"task": args.task, "rounds": args.rounds, "machine": bench.machine(),
              "command": "python -m benchmarks.bench_first_picture " + " ".join(sys.argv[1:] if argv is None else argv),
              "rows": []}
    print(f"{args.task}, medians of {args.rounds} fresh processes each:")
    print(f"{'workers':>7}  {'shader':<19} {'make s':>7} {'reset s':>8} {'process s':>9} {'steps/s':>8}")
    for w in args.workers:
        medians = {}
        for name in SHADERS:
            rows = runs[(w, name)]
            medians[name] = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
            m = medians[name]
            print(f"{w:>7}  {name:<19} {m['make_s']:>7.2f} {m['reset_s']:>8.2f} {m['process_s']:>9.2f} "
                  f"{m['steps_per_s']:>8.1f}")
            result["rows"].append({"workers": w, "shader": name, "median": m, "runs": rows})
        stock, lut_free = medians["stock minimal"], medians["without BRDF table"]
        ratio = (stock["make_s"] + stock["reset_s"]) / (lut_free["make_s"] + lut_free["reset_s"])
        print(f"{w:>7}  make + first reset: {ratio:.1f}x faster without the table; "
              f"a fresh process ends {stock['process_s'] - lut_free['process_s']:.1f} s sooner")
        result["rows"][-1]["speedup_make_and_reset"] = ratio
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"  wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
