"""Diagnostic: how a policy's own rollouts leave the expert's path, from a cache of expert-labelled rollouts.

Roll the policy out with expert labels (``nativemem collect --policy CKPT --expert-labels``), build the
cache (``nativemem dataset build``), then run this on it. Per episode it prints:

- ``stuck_from``: the first step from which the tool centre point moves less than --still-mm per step
  for --still-steps steps in a row while the policy keeps commanding motion (|a_xyz| > 0.1): the arm
  pushes against its reach or the table instead of going where the expert would;
- the policy's and the expert's mean xyz command over the stuck steps, and the cosine between them
  (-1: the policy pushes exactly away from where the expert would go);
- the mean first-step error per action dimension over the whole episode, and the stage reached.

The tool centre point is read from the proprioceptive state's last 7 numbers (the TCP pose, position first).

Usage: python scripts/diag_rollouts.py CACHE [--still-mm 1.0] [--still-steps 20] [--json OUT]
"""
import argparse
import json

import torch

from nativemem_rl.collectors.dataset import EpisodeDataset

MOVING_COMMAND = 0.1  # |a_xyz| above this is a command to move (the experts command 0.5 when far)


def stuck_from(tcp: torch.Tensor, command: torch.Tensor, still_mm: float, still_steps: int) -> int | None:
    """First step t from which the TCP moves < still_mm per step for still_steps steps while |command| is large."""
    moved_mm = (tcp[1:] - tcp[:-1]).norm(dim=-1) * 1000
    stuck = (moved_mm < still_mm) & (command[:-1, :3].norm(dim=-1) > MOVING_COMMAND)
    for t in range(len(stuck) - still_steps + 1):
        if bool(stuck[t:t + still_steps].all()):
            return t
    return None


def episode_report(episode, still_mm: float = 1.0, still_steps: int = 20) -> dict:
    """episode: TensorDict [T] with "action", ("expert", "action"), ("observation", "state"), ("next", "stage")."""
    if ("expert", "action") not in episode.keys(include_nested=True):
        raise KeyError('the cache has no ("expert", "action") labels: collect the rollouts with --expert-labels')
    tcp = episode["observation", "state"][:, -7:-4].double()
    policy, expert = episode["action"].double(), episode["expert", "action"].double()
    start = stuck_from(tcp, policy, still_mm, still_steps)
    report = {"length": len(episode), "stage_reached": int(episode["next", "stage"].max()), "stuck_from": start,
              "mae_per_action_dim": [round(v, 3) for v in (policy - expert).abs().mean(0).tolist()]}
    if start is not None:
        p, e = policy[start:, :3].mean(0), expert[start:, :3].mean(0)
        report.update(stuck_tcp_mm=[round(v) for v in (tcp[start:].mean(0) * 1000).tolist()],
                      stuck_policy_xyz=[round(v, 2) for v in p.tolist()],
                      stuck_expert_xyz=[round(v, 2) for v in e.tolist()],
                      stuck_cosine=round(float(torch.nn.functional.cosine_similarity(p, e, dim=0)), 2))
    return report


def rollout_report(cache: str, still_mm: float = 1.0, still_steps: int = 20) -> dict:
    data = EpisodeDataset(cache).data
    episodes = [episode_report(data[data["episode"] == e], still_mm, still_steps) for e in data["episode"].unique()]
    stuck = [r for r in episodes if r["stuck_from"] is not None]
    return {"cache": cache, "episodes": episodes, "stuck": len(stuck),
            "stuck_share_of_steps": round(sum(r["length"] - r["stuck_from"] for r in stuck)
                                          / max(1, sum(r["length"] for r in episodes)), 3)}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("cache")
    parser.add_argument("--still-mm", type=float, default=1.0, help="TCP motion per step counted as still (mm)")
    parser.add_argument("--still-steps", type=int, default=20, help="consecutive still steps that make a stall")
    parser.add_argument("--json", help="also write the report here")
    args = parser.parse_args()
    result = rollout_report(args.cache, args.still_mm, args.still_steps)
    for i, r in enumerate(result["episodes"]):
        print(i, r)
    print(f"stuck episodes: {result['stuck']} of {len(result['episodes'])}; "
          f"share of all steps spent stuck: {result['stuck_share_of_steps']:.0%}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
