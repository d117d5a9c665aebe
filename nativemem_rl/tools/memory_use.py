"""``nativemem diag memory``: does a policy act on its memory, or only on the frame it sees?

A memory policy that ignores its memory token still reaches the objects in view, and on a memory task it
then succeeds about as often as a guess (ObserveAndPickup: the object it picks is a third of the time the one
shown). This diagnostic measures that directly on recorded rows, with no rollout: for rows drawn from a
dataset cache, the policy's action chunk (deterministic sampling) with the memory the episode's own frames
give at that row (the checkpoint's own schedule, tokenized by its own tokenizer), with the memory another
episode of the same task gives at the same step (its frames up to there), and with no memory at all; each
against the expert's chunk at that row.

Reported, over the rows:
- ``relative_change``: mean |chunk(own) - chunk(other)| / |chunk(own)|: how much another episode's memory
  moves the action (0: the memory tokens are not read at all);
- ``relative_change_none``: the same with the memory taken out;
- ``error_own`` / ``error_other`` / ``error_none``: mean L1 distance to the expert's chunk with each;
- ``own_closer``: the share of rows where the own memory's chunk is closer to the expert's than the other
  episode's (about half when the memory does not matter; below one where the other episode happens to need
  the same action, e.g. the same object shown).

``--from-step N`` draws only rows at step >= N, e.g. after the cue has gone, where only the memory holds it.

Usage: nativemem diag memory --policy models/nativemem-putbackblock --data runs/pb_conv/cache
       [--task PutBackBlock-v1] [--rows 256] [--from-step 0] [--seed 0] [--json OUT]
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torchrl.data.vla import ACTION_CHUNK_KEY

from ..collectors.dataset import EpisodeDataset
from ..memory.schedule import MemorySchedule
from ..model.checkpoint import load_checkpoint, read_meta
from ..train.batches import loss_batch
from .instruction_use import with_memory_rows


def _rows(dataset: EpisodeDataset, task: str | None, count: int, from_step: int, generator: torch.Generator):
    """Rows at step >= ``from_step`` of the episodes of ``task`` (every task by default) and, for each, another
    episode of the same task long enough to give a memory at that step, drawn uniformly."""
    files = dataset.manifest["files"]
    tasks = sorted({f["task"] for f in files})
    if task is not None and task not in tasks:
        raise ValueError(f"--task {task}: {dataset.path} has no episodes of it (it has {tasks})")
    lengths = dataset.lengths.tolist()
    peers = {e: [p for p, g in enumerate(files) if g["task"] == f["task"] and p != e]
             for e, f in enumerate(files) if task in (None, f["task"])}
    rows = [(e, t) for e, others in peers.items() if others
            for t in range(from_step, min(lengths[e], max(lengths[p] for p in others)))]
    if not rows:
        raise ValueError(f"{dataset.path}: no row at step >= {from_step} of "
                         f"{task or 'any task'} with another episode of the same task that long; nothing to swap")
    order = torch.randperm(len(rows), generator=generator)[:count].sort().values.tolist()
    picked, other = [], []
    for e, t in (rows[i] for i in order):
        candidates = [p for p in peers[e] if lengths[p] > t]
        picked.append(int(dataset.starts[e]) + t)
        other.append(candidates[int(torch.randint(len(candidates), (1,), generator=generator))])
    return torch.tensor(picked), torch.tensor(other)


def memory_use(policy_path: str, data: str, *, task: str | None = None, rows: int = 256, from_step: int = 0,
               seed: int = 0, batch_size: int = 32) -> dict:
    """Measure how much ``policy_path``'s action chunks depend on its memory on rows of ``data``."""
    if rows < 1:
        raise ValueError(f"--rows {rows}: must be >= 1")
    if from_step < 0:
        raise ValueError(f"--from-step {from_step}: must be >= 0")
    policy, tokenizer, _ = load_checkpoint(policy_path)
    if tokenizer is None:
        raise ValueError(f"{policy_path}: a memory-free checkpoint (no memory tokenizer); nothing to swap")
    policy.eval()
    dataset = EpisodeDataset(data)
    generator = torch.Generator().manual_seed(seed)
    picked, other_episode = _rows(dataset, task, rows, from_step, generator)
    views = [("observation", v) for v in policy.config.views]
    schedule = MemorySchedule.from_checkpoint(read_meta(policy_path))
    common = dict(lengths=dataset.lengths, vocabulary=policy.vocabulary, instructions=dataset.instructions,
                  horizon=policy.config.chunk_size, max_words=policy.config.max_words, memory="cached",
                  views=views, target="expert")
    sums = dict.fromkeys(("relative_change", "relative_change_none", "error_own", "error_other", "error_none",
                          "own_closer"), 0.0)
    for index, episodes in zip(picked.split(batch_size), other_episode.split(batch_size)):
        sampled = dataset.data[index]
        sampled.set("index", index)
        swapped = sampled.clone()
        swapped.set("episode", episodes.reshape(sampled.get("episode").shape))  # same step, another episode
        batch = loss_batch(dataset.data, sampled, token_cache=with_memory_rows(dataset, sampled, tokenizer,
                                                                                schedule, views), **common)
        other = loss_batch(dataset.data, swapped, token_cache=with_memory_rows(dataset, swapped, tokenizer,
                                                                                schedule, views), **common)
        expert = batch.get(ACTION_CHUNK_KEY)  # the expert's chunk (target="expert")
        images = torch.stack([batch.get(v) for v in views], 1)
        state, words = batch.get(("observation", "state")), batch.get(("language", "tokens"))
        with torch.no_grad():
            own = policy.sample_chunk(images, state, words, policy.read_memory(batch))
            alt = policy.sample_chunk(images, state, words, policy.read_memory(other))
            none = policy.sample_chunk(images, state, words, None)
        scale = own.flatten(1).norm(dim=1).clamp_min(1e-8)
        errors = {name: (chunk - expert).abs().mean((1, 2)) for name, chunk in
                  (("own", own), ("other", alt), ("none", none))}
        sums["relative_change"] += float(((own - alt).flatten(1).norm(dim=1) / scale).sum())
        sums["relative_change_none"] += float(((own - none).flatten(1).norm(dim=1) / scale).sum())
        for name, error in errors.items():
            sums[f"error_{name}"] += float(error.sum())
        sums["own_closer"] += float((errors["own"] < errors["other"]).float().sum())
    n = len(picked)
    tasks = sorted({dataset.manifest["files"][int(e)]["task"] for e in dataset.data.get("episode")[picked].reshape(-1)})
    return {"policy": str(policy_path), "data": str(data), "tasks": tasks, "rows": n, "from_step": from_step,
            "seed": seed, **{k: v / n for k, v in sums.items()}}


def format_report(report: dict) -> str:
    return (f"{report['policy']} on {report['rows']} rows of {', '.join(report['tasks'])} "
            f"(steps >= {report['from_step']}):\n"
            f"  relative change of the chunk with another episode's memory: {report['relative_change']:.3f}, "
            f"with none: {report['relative_change_none']:.3f}\n"
            f"  L1 to the expert's chunk: own memory {report['error_own']:.4f}, another episode's "
            f"{report['error_other']:.4f}, none {report['error_none']:.4f}; own closer in "
            f"{100 * report['own_closer']:.0f}% of rows")


def run(args) -> dict:
    report = memory_use(args.policy, args.data, task=args.task, rows=args.rows, from_step=args.from_step,
                        seed=args.seed)
    print(format_report(report))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    return report
