#!/usr/bin/env python
"""Success of a task's scripted expert and of its memory-free variant over many seeds.

    python scripts/expert_report.py --task PutBackBlock-v1 --episodes 100

Prints a Markdown table (success, failure, cumulative stage rates, mean length)
and writes the same numbers as JSON (``--json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

from tqdm import tqdm

from nativemem_rl.collectors.episodes import run_episode, summarize
from nativemem_rl.envs import make_env, make_expert


def evaluate(task: str, episodes: int, memory_free: bool, first_seed: int, task_kwargs: dict) -> dict:
    env = make_env(task, obs_mode="state", **task_kwargs)
    expert = make_expert(task, memory_free=memory_free, seed=first_seed)
    results = []
    bar = tqdm(range(first_seed, first_seed + episodes), desc=f"{task} {'memory-free' if memory_free else 'expert'}",
               file=sys.stderr)
    for seed in bar:
        results.append(summarize(run_episode(env, expert, seed), seed))
        bar.set_postfix(success=f"{sum(r.success for r in results) / len(results):.2f}")
    env.close()
    max_stage = max([r.stage for r in results] + [1])
    return {
        "task": task, "policy": "memory-free expert" if memory_free else "expert", "episodes": episodes,
        "success": sum(r.success for r in results) / episodes,
        "failed": sum(r.failed for r in results) / episodes,
        "stage_rates": {f"S{s}": sum(r.stage >= s for r in results) / episodes for s in range(1, max_stage + 1)},
        "mean_length": statistics.mean(r.length for r in results),
        "max_length": max(r.length for r in results),
        "time_limit": env.max_episode_steps if hasattr(env, "max_episode_steps") else None,
        "failed_seeds": [r.seed for r in results if not r.success],
    }


def markdown(rows: list[dict]) -> str:
    lines = ["| task | policy | episodes | success | failed | stages | mean length | time limit |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        stages = " ".join(f"{k} {v:.2f}" for k, v in r["stage_rates"].items())
        lines.append(f"| {r['task']} | {r['policy']} | {r['episodes']} | {r['success']:.2f} | {r['failed']:.2f} "
                     f"| {stages} | {r['mean_length']:.1f} | {r['time_limit']} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", action="append", required=True, help="task id (repeatable)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="first seed; episodes use seed, seed+1, ...")
    parser.add_argument("--no-memory-free", action="store_true", help="skip the memory-free expert")
    parser.add_argument("--delay-steps", type=int, default=None, help="task delay_steps option")
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    args = parser.parse_args(argv)
    kwargs = {} if args.delay_steps is None else {"delay_steps": args.delay_steps}
    rows = []
    for task in args.task:
        rows.append(evaluate(task, args.episodes, False, args.seed, kwargs))
        if not args.no_memory_free:
            rows.append(evaluate(task, args.episodes, True, args.seed, kwargs))
    print(markdown(rows))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
