#!/usr/bin/env python
"""Collection throughput: our TorchRL pipeline against the raw ManiSkill loop, in one run.

    python scripts/bench_collect.py [--steps 600] [--task PutBackBlock-v1]

Rows (one env, both 64x64 cameras, random actions unless stated):
  raw       gymnasium loop over the ManiSkill env itself (rgb observations)
  env       nativemem_rl ManiSkillEnv.rollout
  collector TorchRL Collector over ManiSkillEnv
  collect   the full `nativemem collect` path: Collector + expert + MCAP files
Prints steps/s and each row's ratio to raw (target for collector >= 0.9), and JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time

import gymnasium as gym
import torch
from torchrl.collectors import Collector, RandomPolicy

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.envs import make_env
from nativemem_rl.envs.rendering import resolve_render_backend


def raw_loop(task: str, steps: int) -> float:
    env = gym.make(task, obs_mode="rgb", control_mode="pd_ee_delta_pos", render_backend=resolve_render_backend(
        "auto", "rgb"), sensor_configs=dict(width=64, height=64), reward_mode="sparse")
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if bool(terminated.any() or truncated.any()):
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def env_rollout(task: str, steps: int) -> float:
    env = make_env(task, obs_mode="rgb", seed=0)
    env.reset()
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def collector_loop(task: str, steps: int) -> float:
    env = make_env(task, obs_mode="rgb", seed=0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=50, total_frames=steps + 50,
                          auto_register_policy_transforms=False)
    it = iter(collector)
    next(it)  # start-up batch not timed
    start, done = time.perf_counter(), 0
    for batch in it:
        done += batch.numel()
    rate = done / (time.perf_counter() - start)
    collector.shutdown()
    return rate


def collect_path(task: str, steps: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        episodes = max(1, steps // 110)
        result = collect(CollectConfig(task=task, episodes=episodes, out=out, workers=1, progress=False))
        return result.steps_per_second


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = {"raw": raw_loop(args.task, args.steps), "env": env_rollout(args.task, args.steps),
            "collector": collector_loop(args.task, args.steps), "collect: expert + MCAP, incl. start-up": collect_path(args.task,
                                                                                                        args.steps)}
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s); "
          f"task {args.task}, {args.steps} steps, two 64x64 cameras")
    print("| path | steps/s | ratio to raw |\n|---|---|---|")
    for name, rate in rows.items():
        print(f"| {name} | {rate:.1f} | {rate / rows['raw']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"task": args.task, "steps": args.steps, "steps_per_s": rows}, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
