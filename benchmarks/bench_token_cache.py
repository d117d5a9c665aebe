#!/usr/bin/env python
"""Stage-2 q̂ cache after a dataset rebuild: the incremental update against a full recompute, in one run.

    python -m benchmarks.bench_token_cache (--cache CACHE | --collect N) [--add 2] [--tokenizer STAGE1]
                                                  [--reps 2] [--threads 1] [--work DIR] [--json out.json]

The episodes are those of a built dataset cache (``--cache``: the files of its manifest, read from its
source folder) or ``--collect N`` expert episodes of ``--task`` at ``--image-size``. The dataset is built
without the last ``--add`` episodes and its token cache written; then the held-back episodes are added and
the dataset rebuilt, as an iteration of DAgger does. Timed, alternating, ``--reps`` times each:
  incremental  ``write_token_cache`` on the stale cache of the smaller build (reused rows + new episodes)
  full         ``write_token_cache(force=True)``: every row tokenized again
Both include loading the checkpoint and the dataset. The two results are checked to be identical.
``--tokenizer`` defaults to an untrained stage-1 checkpoint of the cpu-small model (the cost of q̂ does
not depend on the weights).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tqdm import tqdm

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.dataset import EpisodeDataset, build_cache, episode_files
from nativemem_rl.tools import bench
from nativemem_rl.train.token_cache import read_token_cache, write_token_cache


def source_episodes(args, work: Path) -> list[Path]:
    if args.cache:
        manifest = json.loads((Path(args.cache) / "manifest.json").read_text())
        files = [Path(manifest["source"]) / f["name"] for f in manifest["files"]]
        missing = [str(p) for p in files if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"{args.cache}/manifest.json: source file(s) missing: {missing[:3]}")
        return files
    collect(CollectConfig(task=args.task, episodes=args.collect, out=str(work / "episodes"), obs_mode="rgb",
                          image_size=args.image_size, workers=1, progress=args.progress))
    return episode_files(work / "episodes")


def untrained_stage1(cache: Path, out: Path) -> Path:
    """The cpu-small model at the dataset's image size, with a fresh memory tokenizer."""
    from nativemem_rl.eval.pipeline import stage_config
    from nativemem_rl.model.checkpoint import save_checkpoint
    from nativemem_rl.model.language import Vocabulary
    from nativemem_rl.model.memory_tokenizer import MemoryTokenizer
    from nativemem_rl.model.policy import NativeMemPolicy

    dataset = EpisodeDataset(cache)
    size = dataset.data.get(("observation", "image")).shape[-1]
    cfg = stage_config(0, "cpu-small", out, [f"model.image_size={size}"])[0]
    torch.manual_seed(0)
    policy = NativeMemPolicy(cfg.model, Vocabulary.from_instructions(dataset.instructions))
    return save_checkpoint(out / "stage1", policy, MemoryTokenizer.from_policy(policy), extra={"untrained": True})


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)
        files = source_episodes(args, work)
        if not 1 <= args.add < len(files):
            raise ValueError(f"--add {args.add}: needs 1 <= add < the {len(files)} episodes")
        demos, cache = work / "demos", work / "cache"
        bench.link_files(files[:-args.add], demos)
        build_cache(demos, cache)
        tokenizer = args.tokenizer or untrained_stage1(cache, work)
        first = write_token_cache(tokenizer, cache, batch_size=args.batch_size)
        stale = work / "stale.safetensors"
        shutil.copy2(first["path"], stale)
        bench.link_files(files[-args.add:], demos)
        build_cache(demos, cache)
        times = {"incremental": [], "full": []}
        results = {}
        for rep in tqdm(range(args.reps), desc="reps", disable=not args.progress):
            for variant in (("incremental", "full") if rep % 2 == 0 else ("full", "incremental")):
                if variant == "incremental":  # a new inode: the tensors read before may map the old file
                    shutil.copy2(stale, work / "stale.tmp")
                    os.replace(work / "stale.tmp", first["path"])
                start = time.perf_counter()
                result = write_token_cache(tokenizer, cache, batch_size=args.batch_size, force=variant == "full")
                times[variant].append(time.perf_counter() - start)
                results[variant] = read_token_cache(result["path"], cache, expect_hash=result["tokenizer_hash"])[0].clone()
                results[variant + "_info"] = result
        inc, full = results["incremental_info"], results["full_info"]
        seconds = {k: round(statistics.median(v), 3) for k, v in times.items()}
        return {"machine": bench.machine(), "source": args.cache or f"{args.collect} x {args.task} at "
                f"{args.image_size}px (collected)", "tokenizer": str(args.tokenizer or "untrained cpu-small stage 1"),
                "episodes": len(files), "added": args.add, "rows": inc["rows"], "reused_rows": inc["reused_rows"],
                "computed_rows": inc["computed_rows"], "full_computed_rows": full["computed_rows"],
                "identical": torch.equal(results["incremental"], results["full"]), "reps": args.reps,
                "seconds": seconds, "all_seconds": {k: [round(t, 3) for t in v] for k, v in times.items()},
                "full_over_incremental": round(seconds["full"] / seconds["incremental"], 2),
                "rows_over_computed": round(inc["rows"] / inc["computed_rows"], 2)}


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}")
    print(f"{result['source']}; {result['episodes']} episodes, the last {result['added']} added; "
          f"tokenizer {result['tokenizer']}")
    print("| variant | rows computed | rows reused | median s |\n|---|---|---|---|")
    print(f"| incremental | {result['computed_rows']} | {result['reused_rows']} | "
          f"{result['seconds']['incremental']:.2f} |")
    print(f"| full | {result['full_computed_rows']} | 0 | {result['seconds']['full']:.2f} |")
    print(f"full / incremental: {result['full_over_incremental']:.2f} (rows / computed rows: "
          f"{result['rows_over_computed']:.2f}); identical q̂: {result['identical']}")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--cache", help="a built dataset cache whose source episode files are still there")
    source.add_argument("--collect", type=int, metavar="N", help="collect N expert episodes instead")
    p.add_argument("--task", default="PutBackBlock-v1", help="task of --collect")
    p.add_argument("--image-size", type=int, default=64, help="image size of --collect")
    p.add_argument("--add", type=int, default=2, help="episodes added by the rebuild (the last ones)")
    p.add_argument("--tokenizer", help="stage 1 checkpoint (default: an untrained cpu-small one)")
    p.add_argument("--reps", type=int, default=2, help="timed calls per variant")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", help="folder for the temporary dataset copies (default: the system's temp)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json")
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    return bench.report(run(args), "bench_token_cache.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
