"""Diagnostic: how a policy's own rollouts leave the expert's path, from a cache of expert-labelled rollouts.

Roll the policy out with expert labels (``nativemem collect --policy CKPT --expert-labels``), build the
cache (``nativemem dataset build``), then run this on it. Per episode it prints:

- ``stuck_runs``: (first step, steps) of each stretch in which the arm was stuck: the tool centre point
  moves less than 1 mm per step for at least 20 steps while the policy keeps commanding motion
  (|a_xyz| > 0.1), pushing against its reach or the table instead of going where the expert would;
  ``stuck_since``: the first step of the stretch that lasts to the end (the evaluator's "arm stuck" failure);
- from the first stuck step on: the policy's and the expert's mean xyz command and the cosine between them
  (-1: the policy pushes exactly away from where the expert would go);
- the mean first-step error per action dimension over the whole episode, and the stage reached.

The tool centre point is read from the proprioceptive state's last 7 numbers (the TCP pose, position first).

With --plot the tool-centre paths are drawn (top view x-y and side view x-z), stuck stretches as red crosses,
over the box of every position in --demos (the training cache) when given.

Usage: python scripts/diag_rollouts.py CACHE [--json OUT] [--plot OUT.png [--demos TRAINING_CACHE]]
"""
import argparse
import json

import torch

from nativemem_rl.collectors.dataset import EpisodeDataset
from nativemem_rl.evaluation import stuck_runs, stuck_since


def tcp_path(episode) -> torch.Tensor:
    """[T, 3] tool-centre positions (m): the position part of the TCP pose that ends the proprioceptive state."""
    return episode["observation", "state"][:, -7:-4].double()


def episodes(cache: str) -> list:
    dataset = EpisodeDataset(cache)
    return [dataset.episode(i) for i in range(len(dataset.lengths))]


def episode_report(episode) -> dict:
    """episode: TensorDict [T] with "action", ("expert", "action"), ("observation", "state"), ("next", "stage")."""
    if ("expert", "action") not in episode.keys(include_nested=True):
        raise KeyError('the cache has no ("expert", "action") labels: collect the rollouts with --expert-labels')
    tcp = tcp_path(episode)
    policy, expert = episode["action"].double(), episode["expert", "action"].double()
    runs = stuck_runs(tcp, policy[:-1, :3])  # the last state has no next position
    report = {"length": len(episode), "stage_reached": int(episode["next", "stage"].max()),
              "stuck_since": stuck_since(runs, len(episode) - 1),
              "stuck_steps": sum(n for _, n in runs), "stuck_runs": runs,
              "mae_per_action_dim": [round(v, 3) for v in (policy - expert).abs().mean(0).tolist()]}
    if runs:
        start = runs[0][0]
        p, e = policy[start:, :3].mean(0), expert[start:, :3].mean(0)
        report.update(stuck_tcp_mm=[round(v) for v in (tcp[start:].mean(0) * 1000).tolist()],
                      stuck_policy_xyz=[round(v, 2) for v in p.tolist()],
                      stuck_expert_xyz=[round(v, 2) for v in e.tolist()],
                      stuck_cosine=round(float(torch.nn.functional.cosine_similarity(p, e, dim=0)), 2))
    return report


def rollout_report(cache: str) -> dict:
    reports = [episode_report(episode) for episode in episodes(cache)]
    return {"cache": cache, "episodes": reports,
            "ended_stuck": sum(r["stuck_since"] is not None for r in reports),
            "ever_stuck": sum(bool(r["stuck_runs"]) for r in reports),
            "stuck_share_of_steps": round(sum(r["stuck_steps"] for r in reports)
                                          / max(1, sum(r["length"] for r in reports)), 3)}


def plot_paths(report: dict, out: str, demos: str | None = None) -> None:
    """Tool-centre paths of ``rollout_report``'s episodes, their stuck runs marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    views = ((0, 1, "y"), (0, 2, "z"))
    if demos:
        seen = tcp_path(EpisodeDataset(demos).data) * 1000
        low, high = seen.min(0).values, seen.max(0).values
        for ax, (i, j, _) in zip(axes, views):
            ax.add_patch(plt.Rectangle((low[i], low[j]), high[i] - low[i], high[j] - low[j], color="0.85",
                                       label=f"every demonstrated position ({demos})"))
    for episode, episode_result in zip(episodes(report["cache"]), report["episodes"]):
        tcp = tcp_path(episode) * 1000
        for ax, (i, j, _) in zip(axes, views):
            ax.plot(tcp[:, i], tcp[:, j], lw=1, alpha=0.8)
            ax.plot(tcp[0, i], tcp[0, j], "k.", ms=4)
            for start, _ in episode_result["stuck_runs"]:
                ax.plot(tcp[start, i], tcp[start, j], "rx", ms=10, mew=2)
    for ax, (i, j, name) in zip(axes, views):
        ax.set_xlabel("tool centre x (mm)")
        ax.set_ylabel(f"tool centre {name} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
    axes[0].plot([], [], "rx", ms=10, mew=2, label="stuck (still >= 20 steps while commanded to move)")
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"tool-centre paths of the rollouts in {report['cache']} (dot: start)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("cache")
    parser.add_argument("--json", help="also write the report here")
    parser.add_argument("--plot", help="draw the tool-centre paths into this PNG")
    parser.add_argument("--demos", help="training cache whose positions are drawn as a box under --plot")
    args = parser.parse_args()
    result = rollout_report(args.cache)
    for i, r in enumerate(result["episodes"]):
        print(i, r)
    print(f"episodes stuck for >= 1 s: {result['ever_stuck']} of {len(result['episodes'])}, stuck at the end: "
          f"{result['ended_stuck']}; share of all steps spent stuck: {result['stuck_share_of_steps']:.0%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
    if args.plot:
        plot_paths(result, args.plot, args.demos)
        print("written:", args.plot)
