#!/usr/bin/env python
"""Collection throughput: our TorchRL pipeline against the raw ManiSkill loop, in one run.

    python -m benchmarks.bench_collect [--steps 600] [--task PutBackBlock-v1]

Rows (one env, both 64x64 cameras, random actions unless stated):
  raw       gymnasium loop over the ManiSkill env itself (rgb observations)
  env       nativemem_rl ManiSkillEnv.rollout
  collector TorchRL Collector over ManiSkillEnv
  collect   the full `nativemem collect` path: Collector + expert + MCAP files
The first three are stepped in alternating chunks of 50 steps, so load from other
processes falls on them alike; the collect row runs after them and includes its
start-up. Prints steps/s and each row's ratio to raw (target for collector >= 0.9),
and JSON.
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
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from nativemem_rl.collectors.collect import CollectConfig, collect
from nativemem_rl.envs import make_env
from nativemem_rl.envs.camera_shader import camera_sensor_configs
from nativemem_rl.envs.rendering import resolve_render_backend

CHUNK = 50  # steps each path takes before the next one's turn


def raw_stepper(task: str):
    """``chunk()`` steps the ManiSkill gymnasium env itself ``CHUNK`` times (random actions, reset when done)."""
    render = resolve_render_backend("auto", "rgb")  # and the cameras ManiSkillEnv gives it, shader included
    env = gym.make(task, obs_mode="rgb", control_mode="pd_ee_delta_pos", render_backend=render,
                   sensor_configs=camera_sensor_configs(64, render), reward_mode="sparse")
    env.reset(seed=0)

    def chunk() -> None:
        for _ in range(CHUNK):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if bool(terminated.any() or truncated.any()):
                env.reset()

    return chunk, env.close


def env_stepper(task: str):
    """``chunk()``: ``ManiSkillEnv.rollout`` of ``CHUNK`` steps, going on from where the last one ended."""
    env = make_env(task, obs_mode="rgb", seed=0)
    state = {"td": env.reset()}

    def chunk() -> None:
        trajectory = env.rollout(CHUNK, break_when_any_done=False, auto_reset=False, tensordict=state["td"])
        state["td"] = step_mdp(trajectory[..., -1])

    return chunk, env.close


def collector_stepper(task: str):
    """``chunk()``: the next batch of ``CHUNK`` frames of a TorchRL ``Collector`` (its start-up not timed)."""
    env = make_env(task, obs_mode="rgb", seed=0)
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=CHUNK, total_frames=-1,
                          auto_register_policy_transforms=False)
    batches = iter(collector)
    next(batches)
    return lambda: next(batches), collector.shutdown


STEPPERS = {"raw": raw_stepper, "env": env_stepper, "collector": collector_stepper}


def interleaved_rates(task: str, steps: int) -> dict:
    """Steps/s of each stepper, stepped in alternating chunks of ``CHUNK`` so load falls on all alike."""
    chunks = max(1, steps // CHUNK)
    steppers = {name: make(task) for name, make in STEPPERS.items()}
    seconds = dict.fromkeys(steppers, 0.0)
    try:
        for _ in tqdm(range(chunks), desc="chunks"):
            for name, (chunk, _) in steppers.items():
                start = time.perf_counter()
                chunk()
                seconds[name] += time.perf_counter() - start
    finally:
        for _, close in steppers.values():
            close()
    return {name: chunks * CHUNK / s for name, s in seconds.items()}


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
    rows = interleaved_rates(args.task, args.steps)
    rows["collect: expert + MCAP, incl. start-up"] = collect_path(args.task, args.steps)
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
