"""The ``nativemem`` command line."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def quickstart(args) -> int:
    """Collect a few expert episodes with both cameras, write a contact sheet and a summary."""
    from tqdm import tqdm

    from nativemem_rl.collectors.episodes import run_episode, summarize
    from nativemem_rl.envs import make_env, make_expert, strip_privileged
    from nativemem_rl.visualize import contact_sheet

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env = make_env(args.task, obs_mode="rgb", image_size=args.image_size)
    expert = make_expert(args.task)
    episodes, summaries = [], []
    for seed in tqdm(range(args.seed, args.seed + args.episodes), desc=f"{args.task} expert episodes"):
        rollout = run_episode(env, expert, seed)
        summaries.append(summarize(rollout, seed))
        episodes.append((f"seed {seed}", strip_privileged(rollout)))
        s = summaries[-1]
        print(f"seed {seed}: success={s.success} stage=S{s.stage} length={s.length} steps")
    env.close()
    sheet = contact_sheet(episodes, out / "contact_sheet.png")
    result = {"task": args.task, "episodes": [s.as_dict() for s in summaries],
              "success_rate": sum(s.success for s in summaries) / len(summaries)}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    print(f"success rate {result['success_rate']:.2f}; contact sheet: {sheet}; summary: {out / 'summary.json'}")
    return 0 if result["success_rate"] > 0 else 1


def tasks(args) -> int:
    """List the tasks, their time limits and whether a scripted expert exists."""
    from nativemem_rl.envs import MEMORY_TASKS, STANDARD_TASKS
    from nativemem_rl.envs.experts import EXPERTS

    for task in list(MEMORY_TASKS) + list(STANDARD_TASKS):
        kind = "memory" if task in MEMORY_TASKS else "standard"
        print(f"{task:20s} {kind:9s} expert={'yes' if task in EXPERTS else 'no'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nativemem", description="NativeMEM on TorchRL and ManiSkill3")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("quickstart", help=quickstart.__doc__, description=quickstart.__doc__)
    p.add_argument("--task", default="PutBackBlock-v1")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--out", default="runs/quickstart")
    p.set_defaults(func=quickstart)
    p = sub.add_parser("tasks", help=tasks.__doc__, description=tasks.__doc__)
    p.set_defaults(func=tasks)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
