#!/usr/bin/env python
"""A state-only collection rendered later against a collection that renders as it goes, in one run.

    python -m benchmarks.bench_render_later [--task PutBackBlock-v1] [--episodes 4] [--workers 2]
                                            [--image-size 64] [--max-steps N] [--quick] [--json out.json]

The same episodes (task, seed, expert) are collected three ways into a temporary folder, each timed from the
call to its end (env start-up included):
  rendered     ``collect``: both cameras rendered at every step, frames in the files
  state-only   ``collect(render_later=True)``: no cameras; env states and all but the frames in the files
  render       ``render_dataset`` of the state-only folder: frames drawn from the stored states
Prints steps/s of each (the stored episodes' steps per second; a render draws both views of each step) and of
state-only + render together, and checks the render against the live one: the largest absolute
difference of any pixel of any frame (0-255) between the rendered collection's frames and those rendered
later, the shares of frames identical and of pixels that differ, and the largest difference of the two
collections' env states (the frames are only comparable where the states are equal). The stored state holds
the robot's joint positions, not its link poses: the links of a restored state are placed by forward
kinematics, up to ~2e-7 m from where the simulation had them, which moves an edge pixel now and then.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.collectors.mcap_episodes import CAMERA_TOPICS, SIM_STATE_KEY, read_episode
from nativemem_rl.collectors.render import render_dataset
from nativemem_rl.tools import bench

KINDS = ("rendered", "state-only", "render", "state-only + render")


def _timed(fn):
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start


def compare(live_dir: Path, later_dir: Path) -> dict:
    """Largest pixel and state differences of the episodes of two folders (same file names)."""
    pixel, states, frames, identical, pixels, differing = 0, 0.0, 0, 0, 0, 0
    for path in sorted(live_dir.glob("episode_*.mcap")):
        live, _ = read_episode(path)
        later, _ = read_episode(later_dir / path.name)
        states = max(states, float((live.get(SIM_STATE_KEY) - later.get(SIM_STATE_KEY)).abs().max()))
        for key in CAMERA_TOPICS:  # frames 0..T of each view
            a, b = (torch.cat([td.get(key), td.get(("next", *key))[-1:]]).int() for td in (live, later))
            per_pixel = (a - b).abs().amax(1)  # [T+1, H, W]: the largest of the three channels
            diff = per_pixel.flatten(1).amax(1)
            pixel = max(pixel, int(diff.max()))
            frames += diff.numel()
            identical += int((diff == 0).sum())
            pixels += per_pixel.numel()
            differing += int((per_pixel > 0).sum())
    return {"max_abs_pixel_difference": pixel, "identical_frame_share": identical / max(frames, 1),
            "frames_compared": frames, "differing_pixel_share": differing / max(pixels, 1),
            "max_abs_state_difference": states}


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    machine = bench.machine()  # before the collections (a TorchRL collector sets its own thread count)
    task_kwargs = {"max_episode_steps": args.max_steps} if args.max_steps else {}
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        work = Path(tmp)

        def config(out: str, **extra) -> CollectConfig:
            return CollectConfig(task=args.task, episodes=args.episodes, out=str(work / out), workers=args.workers,
                                 seed=args.seed, image_size=args.image_size, task_kwargs=task_kwargs,
                                 progress=args.progress, **extra)

        live, live_s = _timed(lambda: collect(config("rendered")))
        later, later_s = _timed(lambda: collect(config("state_only", render_later=True)))
        drawn, render_s = _timed(lambda: render_dataset(work / "state_only", work / "later", workers=args.workers,
                                                        progress=args.progress))
        steps = sum(read_episode(p)[1]["length"] for p in sorted((work / "later").glob("episode_*.mcap")))
        seconds = {"rendered": live_s, "state-only": later_s, "render": render_s,
                   "state-only + render": later_s + render_s}
        result = {"machine": machine, "task": args.task, "episodes": args.episodes, "workers": args.workers,
                  "image_size": args.image_size, "max_steps": args.max_steps, "seed": args.seed,
                  "steps": steps, "env_steps": {"rendered": live.env_steps, "state-only": later.env_steps},
                  "frames_rendered": drawn.frames, "seconds": {k: round(v, 2) for k, v in seconds.items()},
                  # the stored episodes' steps per second (a collection's workers may play a few steps more)
                  "steps_per_s": {k: round(steps / v, 2) for k, v in seconds.items()},
                  **compare(work / "rendered", work / "later")}
        result["speedup"] = round(seconds["rendered"] / seconds["state-only"], 2)
        result["speedup_with_render"] = round(seconds["rendered"] / seconds["state-only + render"], 2)
        return result


def print_table(result: dict) -> None:
    print(f"machine: {bench.describe(result['machine'])}")
    print(f"{result['task']}: {result['episodes']} expert episodes ({result['steps']} steps), "
          f"{result['workers']} worker(s), both {result['image_size']}x{result['image_size']} cameras")
    print("| path | seconds | steps/s |\n|---|---|---|")
    for kind in KINDS:
        print(f"| {kind} | {result['seconds'][kind]:.1f} | {result['steps_per_s'][kind]:.1f} |")
    print(f"state-only collection {result['speedup']:.2f}x the rendered one's speed; with its render "
          f"{result['speedup_with_render']:.2f}x")
    print(f"frames rendered later vs live: max |pixel difference| {result['max_abs_pixel_difference']} (0-255), "
          f"{result['identical_frame_share']:.1%} of {result['frames_compared']} frames identical, "
          f"{result['differing_pixel_share']:.4%} of their pixels differ; "
          f"max |state difference| {result['max_abs_state_difference']:.3g}")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="PutBackBlock-v1")
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--workers", type=int, default=2, help="env processes of each collection and render processes")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--max-steps", type=int, help="time limit of an episode (default: the task's own)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="1 episode of 10 steps at 16x16, one worker (a smoke run)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--work", help="folder for the temporary episode folders (default: the system's temp)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--json")
    return p


def parse(argv=None) -> argparse.Namespace:
    args = parser().parse_args(argv)
    if args.quick:
        args.episodes, args.max_steps, args.image_size, args.workers = 1, 10, 16, 1
    return args


def main(argv=None) -> int:
    args = parse(argv)
    return bench.report(run(args), "bench_render_later.py", argv, print_table, args.json)


if __name__ == "__main__":
    sys.exit(main())
