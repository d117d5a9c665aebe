#!/usr/bin/env python
"""Dataset cache rebuild after episodes are added: the incremental build against a full one, in one run.

    python -m benchmarks.bench_dataset_build --demos DIR [--add 3] [--reps 2] [--threads 1] [--work DIR]
                                                    [--json out.json]

The ``episode_*.mcap`` files of ``--demos`` are linked (copied across file systems) into a temporary folder
and its cache built; then ``--add N`` episodes are added, as an iteration of DAgger does: copies of the first
N files under new names (``episode_added_*.mcap``, sorted after the others), so each costs what reading a new
file of this dataset costs. Timed, alternating, ``--reps`` times each, every time on a fresh copy of the cache
of the smaller folder:
  incremental  ``build_cache``: the N added files read, the rows of the others taken from the old cache
  full         ``build_cache(force=True)``: every file read again
with the process's peak RSS during each (``bench.PeakMemory``). The two caches are checked to be identical
(manifest byte for byte, every key of every row, NaN padding included).
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

from nativemem_rl.collectors.dataset import MANIFEST, EpisodeDataset, build_cache, episode_files
from nativemem_rl.tools import bench


def same_cache(cache: Path, reference: Path) -> bool:
    if (cache / MANIFEST).read_text() != (reference / MANIFEST).read_text():
        return False
    data, expected = EpisodeDataset(cache).data, EpisodeDataset(reference).data
    if set(data.keys(True, True)) != set(expected.keys(True, True)):
        return False
    try:
        for key in expected.keys(True, True):
            torch.testing.assert_close(data.get(key), expected.get(key), rtol=0, atol=0, equal_nan=True)
    except AssertionError:
        return False
    return True


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    files = episode_files(args.demos)
    if not 1 <= args.add <= len(files):
        raise ValueError(f"--add {args.add}: needs 1 <= add <= the {len(files)} episodes of {args.demos}")
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        demos, before = work / "demos", work / "cache_before"
        bench.link_files(files, demos)
        build_cache(demos, before)
        bench.link_files(files[:args.add], demos, [f"episode_added_{i:06d}.mcap" for i in range(args.add)])
        times, peaks, extras = ({"incremental": [], "full": []} for _ in range(3))
        results = {}
        for rep in tqdm(range(args.reps), desc="reps", disable=not args.progress):
            for variant in (("incremental", "full") if rep % 2 == 0 else ("full", "incremental")):
                cache = work / f"cache_{variant}"
                shutil.rmtree(cache, ignore_errors=True)
                shutil.copytree(before, cache)
                with bench.PeakMemory() as memory:
                    start = time.perf_counter()
                    results[variant] = build_cache(demos, cache, force=variant == "full")
                    times[variant].append(time.perf_counter() - start)
                peaks[variant].append(memory.peak_mb)
                extras[variant].append(memory.extra_mb)
        inc, full = results["incremental"], results["full"]
        seconds = {k: round(statistics.median(v), 3) for k, v in times.items()}
        return {"machine": bench.machine(), "source": str(args.demos), "episodes": inc.episodes, "added": args.add,
                "rows": inc.steps, "read": inc.read, "reused": inc.reused, "full_read": full.read,
                "identical": same_cache(work / "cache_incremental", work / "cache_full"), "reps": args.reps,
                "seconds": seconds, "all_seconds": {k: [round(t, 3) for t in v] for k, v in times.items()},
                "peak_rss_mb": {k: max(v) for k, v in peaks.items()},
                "extra_rss_mb": {k: max(v) for k, v in extras.items()},
                "peak_method": memory.method,
                "full_over_incremental": round(seconds["full"] / seconds["incremental"], 2)}


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}")
    print(f"{result['source']}: {result['episodes']} episodes ({result['rows']} rows) after adding "
          f"{result['added']} (copies of existing files under new names)")
    print("| variant | episodes read | episodes reused | median s | peak RSS MB (above the start) |\n"
          "|---|---|---|---|---|")
    for variant, read, reused in (("incremental", result["read"], result["reused"]), ("full", result["full_read"], 0)):
        print(f"| {variant} | {read} | {reused} | {result['seconds'][variant]:.2f} | "
              f"{result['peak_rss_mb'][variant]:.0f} ({result['extra_rss_mb'][variant]:.0f}) |")
    print(f"full / incremental: {result['full_over_incremental']:.2f}; identical caches: {result['identical']} "
          f"(peak RSS: {result['peak_method']})")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--demos", required=True, help="a folder of episode_*.mcap files (only read)")
    p.add_argument("--add", type=int, default=3, help="episodes added before the timed rebuilds")
    p.add_argument("--reps", type=int, default=2, help="timed builds per variant")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", help="folder for the temporary copies (default: the system's temp)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return bench.report(run(args), "bench_dataset_build.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
