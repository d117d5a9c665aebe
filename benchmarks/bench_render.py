#!/usr/bin/env python
"""Env steps/s with both cameras: ManiSkill's Panda against its decimated-mesh twin, in one run.

    python -m benchmarks.bench_render [--task PutBackBlock-v1] [--steps 120] [--image-size 64]

Three envs, one with each robot and one without cameras (``obs_mode="state"``),
get the same seed and the same scripted expert and are stepped in alternating
chunks, so load from other processes falls on all alike. Prints each one's env
steps/s, the cameras' share of a step (its time less that of the camera-less
step), the ratio, whether all three rollouts visit identical states, and the
per-pixel mean absolute difference of the two robots' frames; writes old and
new frames side by side to ``docs/render_lite_vs_original.png`` and the
numbers to the matching ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from nativemem_rl.envs import VIEWS, make_env, make_expert
from nativemem_rl.envs.lite_meshes import PandaWristCamLite, lite_urdf, visual_triangles
from nativemem_rl.envs.rendering import LITE_MESHES_ENV

ORIGINAL, LITE, NO_CAMERAS = "original", "lite", "no cameras"
ROBOTS = (ORIGINAL, LITE)


def make(args, robot: str):
    """The task's env with the original or the decimated Panda meshes (software renderer), or state only."""
    if robot == NO_CAMERAS:
        return make_env(args.task, obs_mode="state", seed=args.seed)
    before = os.environ.get(LITE_MESHES_ENV)
    os.environ[LITE_MESHES_ENV] = "1" if robot == LITE else "0"
    try:
        env = make_env(args.task, obs_mode="rgb", image_size=args.image_size, seed=args.seed,
                       render_backend="cpu")
    finally:
        if before is None:
            os.environ.pop(LITE_MESHES_ENV)
        else:
            os.environ[LITE_MESHES_ENV] = before
    if env.base.agent.lite_meshes != (robot == LITE):
        raise RuntimeError(f"asked for the {robot} meshes, got the other")
    return env


def run(args) -> dict:
    kinds = (*ROBOTS, NO_CAMERAS)
    envs = {k: make(args, k) for k in kinds}
    experts = {k: make_expert(args.task, seed=args.seed) for k in kinds}
    tds = {k: envs[k].reset() for k in kinds}
    frames = {k: {view: [] for view in VIEWS} for k in ROBOTS}
    states = {k: [] for k in kinds}
    seconds = dict.fromkeys(kinds, 0.0)

    def record(k):
        td = tds[k]
        if k in ROBOTS:
            for view, (_, key) in VIEWS.items():
                frames[k][view].append(td[key][0].permute(1, 2, 0).numpy().copy())
        states[k].append(torch.cat([td["observation", "state"].flatten()]
                                   + [v.float().flatten() for v in td["privileged"].values()]))

    for k in kinds:
        record(k)
    steps_done = 0
    with torch.no_grad(), tqdm(total=args.steps, desc="steps (each env)", file=sys.stderr) as bar:
        while steps_done < args.steps:
            n = min(args.chunk, args.steps - steps_done)
            for k in kinds:
                env, td = envs[k], tds[k]
                t = time.perf_counter()
                for _ in range(n):
                    td = env.step(experts[k](td))["next"]
                    tds[k] = td
                    record(k)
                seconds[k] += time.perf_counter() - t
            steps_done += n
            bar.update(n)
            if any(bool(tds[k]["done"].any()) for k in kinds):
                break
    for env in envs.values():
        env.close()

    sps = {k: steps_done / seconds[k] for k in kinds}
    ms = {k: 1000 / sps[k] for k in kinds}
    state_diff = max(float((states[k][t] - states[ORIGINAL][t]).abs().max())
                     for k in (LITE, NO_CAMERAS) for t in range(len(states[k])))
    mad = {view: float(np.mean([np.abs(a.astype(np.int16) - b.astype(np.int16)).mean()
                                for a, b in zip(frames[ORIGINAL][view], frames[LITE][view])]))
           for view in VIEWS}
    triangles = {ORIGINAL: visual_triangles(PandaWristCamLite.source_urdf_path),
                 LITE: visual_triangles(lite_urdf(PandaWristCamLite.source_urdf_path,
                                                  PandaWristCamLite.decimation_ratio))}
    return {
        "task": args.task, "seed": args.seed, "image_size": args.image_size, "steps": steps_done,
        "steps_per_s": sps, "ratio": sps[LITE] / sps[ORIGINAL],
        # a step's time less that of the same step without cameras
        "camera_ms_per_step": {k: ms[k] - ms[NO_CAMERAS] for k in ROBOTS},
        "visual_triangles": triangles, "decimation_ratio": PandaWristCamLite.decimation_ratio,
        "max_state_difference": state_diff, "mean_abs_pixel_difference": mad,
        "_frames": frames,
    }


def contact_sheet(result: dict, path: Path, timesteps: int = 5) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = result["_frames"]
    n = len(frames[ORIGINAL]["base"])
    picks = np.linspace(0, n - 1, timesteps).round().astype(int)
    columns = [(view, robot) for view in VIEWS for robot in (ORIGINAL, LITE, "diff")]
    fig, axes = plt.subplots(len(picks), len(columns), figsize=(1.6 * len(columns), 1.7 * len(picks)))
    for row, t in enumerate(picks):
        for col, (view, robot) in enumerate(columns):
            ax = axes[row, col]
            if robot == "diff":
                a = frames[ORIGINAL][view][t].astype(np.int16)
                b = frames[LITE][view][t].astype(np.int16)
                # x4 so that small differences are visible at all
                img = np.clip(4 * np.abs(a - b), 0, 255).astype(np.uint8)
            else:
                img = frames[robot][view][t]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title({ORIGINAL: f"{view}\noriginal", LITE: f"{view}\nlite", "diff": f"{view}\n|diff| x4"}[robot],
                             fontsize=8)
            if col == 0:
                ax.set_ylabel(f"step {t}", fontsize=8)
    mad = result["mean_abs_pixel_difference"]
    fig.suptitle(f"{result['task']} seed {result['seed']}: original vs lite Panda meshes "
                 f"(mean |diff| base {mad['base']:.2f}, wrist {mad['wrist']:.2f} of 255)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="PutBackBlock-v1")
    parser.add_argument("--steps", type=int, default=120, help="expert steps per robot (stops early at done)")
    parser.add_argument("--chunk", type=int, default=10, help="steps per robot before switching to the other")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--out", type=Path, default=Path("docs/render_lite_vs_original.png"))
    args = parser.parse_args(argv)

    result = run(args)
    contact_sheet(result, args.out)
    result.pop("_frames")
    args.out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    sps, cams = result["steps_per_s"], result["camera_ms_per_step"]
    print(f"{args.task}, both {args.image_size}x{args.image_size} cameras, {result['steps']} expert steps each:")
    for k in ROBOTS:
        print(f"  {k + ' meshes':18s} {sps[k]:6.1f} env steps/s  ({1000 / sps[k]:5.1f} ms/step, cameras {cams[k]:5.1f})"
              f"   visual triangles {result['visual_triangles'][k]}")
    print(f"  {NO_CAMERAS + ' (state)':18s} {sps[NO_CAMERAS]:6.1f} env steps/s  ({1000 / sps[NO_CAMERAS]:5.1f} ms/step)")
    print(f"  ratio lite/original   {result['ratio']:.2f}x")
    print(f"  states identical in all three: {result['max_state_difference'] == 0.0} "
          f"(max |difference| {result['max_state_difference']:.3g})")
    mad = result["mean_abs_pixel_difference"]
    print(f"  mean |pixel difference| (0-255): base {mad['base']:.3f}, wrist {mad['wrist']:.3f}")
    print(f"  wrote {args.out} and {args.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
