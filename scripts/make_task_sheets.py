#!/usr/bin/env python
"""Contact sheets of the memory tasks: both camera views at an expert episode's key moments.

    python scripts/make_task_sheets.py                  # all six memory tasks -> docs/tasks/
    python scripts/make_task_sheets.py --task SwapBlocks-v1 --seed 3

Key moments: the start, the cue while it is shown and just after it is gone
(lights, displayed object, scanner lamp), every decision point (the end of the
wait at the neutral pose, where different histories look the same), every
stage reached, and the end of the episode. Writes ``<out>/<task>.png`` per task and
``<out>/sheets.json`` (task, seed, moments with step, label and stage).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from nativemem_rl.collectors.episodes import run_episode  # noqa: E402
from nativemem_rl.envs import MEMORY_TASKS, VIEWS, make_env, make_expert  # noqa: E402
from nativemem_rl.envs.tasks.common import NEUTRAL_TCP, RETURN_STEPS  # noqa: E402

MAX_COLUMNS = 10


def cue_moments(task: str, rollout) -> list[tuple[int, str]]:
    """Steps at which the task's cue is shown and just after it is gone."""
    from nativemem_rl.envs.tasks import click_buttons_hard as cbh, grocery_checkout as gc, observe_and_pickup as oap

    if task == "ClickButtonsHard-v1":
        period = cbh.LIGHT_STEPS + cbh.GAP_STEPS
        return [(k * period + cbh.LIGHT_STEPS // 2, f"light {k + 1} on") for k in range(3)] + \
               [(cbh.CUE_STEPS + 2, "lights over")]
    if task == "ObserveAndPickup-v1":
        return [(oap.DISPLAY_STEPS // 2, "object shown"), (oap.DISPLAY_STEPS + 2, "object gone")]
    if task == "GroceryCheckout-v1":
        stage = rollout["stage"].reshape(-1)
        scans = (torch.nonzero(stage[1:] != stage[:-1]).reshape(-1) + 1).tolist()
        return [(t, f"scan {k + 1}, lamp lit") for k, t in enumerate(scans)]
    return []


def key_moments(task: str, rollout) -> list[tuple[int, str]]:
    length = rollout.shape[0]
    priv = rollout["privileged"]
    # The end of a wait at the neutral pose (PutBackBlock does not wait before its first move).
    at_neutral = (priv["tcp_pos"] - torch.tensor(NEUTRAL_TCP)).norm(dim=-1) < 0.01
    decisions = torch.nonzero((priv["steps_since_event"][:, 0] == RETURN_STEPS + priv["delay_steps"][:, 0])
                              & at_neutral)
    moments = [(0, "start")] + cue_moments(task, rollout)
    moments += [(t, f"decision {k + 1}") for k, t in enumerate(decisions.reshape(-1).tolist())]
    stage = rollout["stage"].reshape(-1)
    moments += [(t, f"S{int(stage[t])} reached") for t in (torch.nonzero(stage[1:] != stage[:-1]).reshape(-1) + 1).tolist()]
    moments.append((length, "end"))  # the observation after the last action
    merged: dict[int, str] = {}
    for t, label in sorted(m for m in moments if 0 <= m[0] <= length):
        merged[t] = f"{merged[t]}, {label}" if t in merged else label
    picked = sorted(merged.items())
    while len(picked) > MAX_COLUMNS:  # drop plain stage frames first, then thin evenly
        plain = [i for i, (_, label) in enumerate(picked) if label.startswith("S") and i not in (0, len(picked) - 1)]
        picked.pop(plain[0] if plain else len(picked) // 2)
    return picked


def frame(rollout, t: int):
    """The observation at step t; t == len(rollout) is the one after the last action."""
    return rollout[t] if t < rollout.shape[0] else rollout[-1]["next"]


def sheet(task: str, rollout, moments, path: Path) -> None:
    views = list(VIEWS)
    fig, axes = plt.subplots(len(views), len(moments), figsize=(1.8 * len(moments), 2.0 * len(views) + 0.3),
                             squeeze=False)
    for c, (t, label) in enumerate(moments):
        for r, view in enumerate(views):
            ax = axes[r][c]
            ax.axis("off")
            obs = frame(rollout, t)
            ax.imshow(obs[VIEWS[view][1]].permute(1, 2, 0).cpu().numpy())
            if r == 0:
                outcome = " (success)" if bool(obs["success"]) else " (failed)" if bool(obs["fail"]) else ""
                ax.set_title(f"t={t} S{int(obs['stage'])}\n{label}{outcome}", fontsize=7)
        axes[0][0].text(-0.08, 0.5, "base", transform=axes[0][0].transAxes, rotation=90, va="center", fontsize=8)
        axes[1][0].text(-0.08, 0.5, "wrist", transform=axes[1][0].transAxes, rotation=90, va="center", fontsize=8)
    fig.suptitle(f"{task}: expert episode, key moments (decision = end of the wait at the neutral pose)", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", action="append", default=None, help="task id (repeatable; default: all memory tasks)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--out", default="docs/tasks", help="folder for <task>.png and sheets.json")
    args = parser.parse_args(argv)
    out = Path(args.out)
    results = []
    for task in tqdm(args.task or list(MEMORY_TASKS), desc="contact sheets", file=sys.stderr):
        env = make_env(task, obs_mode="rgb", image_size=args.image_size)
        rollout = run_episode(env, make_expert(task), args.seed)[0]
        env.close()
        moments = key_moments(task, rollout)
        sheet(task, rollout, moments, out / f"{task}.png")
        last = rollout[-1]["next"]
        results.append({"task": task, "seed": args.seed, "png": str(out / f"{task}.png"),
                        "success": bool(last["success"]), "length": int(rollout.shape[0]),
                        "moments": [{"step": t, "label": label, "stage": int(frame(rollout, t)["stage"])}
                                    for t, label in moments]})
        print(f"{task}: {len(moments)} moments, success={results[-1]['success']} -> {out / f'{task}.png'}")
    merged = {r["task"]: r for r in results}
    index = out / "sheets.json"
    if index.exists():
        merged = {**{r["task"]: r for r in json.loads(index.read_text())}, **merged}
    index.write_text(json.dumps([merged[t] for t in MEMORY_TASKS if t in merged], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
