"""``nativemem diag instruction``: does a policy act on its instruction, or only on what it sees?

On tasks whose instruction changes the right action (ClickButtons names the press order), a policy that
ignores the words can still reach the scene's objects, and succeeds only by chance. This diagnostic
measures that directly on recorded rows, with no rollout: for rows drawn from a dataset cache, the policy's
action chunk (deterministic sampling, the memory it would hold at that row: the checkpoint's own schedule
over the episode's frames, tokenized by its own tokenizer) with the episode's instruction and with another
instruction of the same task drawn from the cache, and the expert's chunk at that row.

Reported, over the rows:
- ``relative_change``: mean |chunk(own) - chunk(other)| / |chunk(own)|: how much the words move the action
  (0: the instruction is not read at all);
- ``error_own`` / ``error_other``: mean L1 distance to the expert's chunk with the episode's instruction and
  with the other one; a policy that uses the words is closer with its own;
- ``own_closer``: the share of rows where the own instruction's chunk is the closer one (about half when the
  words do not matter, by ties and noise).

Rows come from the episodes of ``--task`` (or every task with more than one instruction); an instruction
of another task is never swapped in.

Usage: nativemem diag instruction --policy models/nativemem-clickbuttons --data runs/cb_conv/cache
       [--task ClickButtons-v1] [--rows 256] [--seed 0] [--json OUT]
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data.vla import ACTION_CHUNK_KEY

from ..collectors.dataset import EpisodeDataset, history_indices
from ..memory.schedule import MemorySchedule
from ..model.checkpoint import load_checkpoint, read_meta
from ..model.language import words
from ..train.batches import loss_batch


def _rows(dataset: EpisodeDataset, task: str | None, count: int, generator: torch.Generator):
    """Storage rows of the episodes of ``task`` whose task has several instructions, and the instruction ids
    each task uses."""
    files = dataset.manifest["files"]
    by_task: dict[str, set[int]] = {}
    for f in files:
        by_task.setdefault(f["task"], set()).add(dataset.instructions.index(f["instruction"]))
    if task is not None and task not in by_task:
        raise ValueError(f"--task {task}: {dataset.path} has no episodes of it (it has {sorted(by_task)})")
    wanted = {t for t, ids in by_task.items() if len(ids) > 1 and task in (None, t)}
    if not wanted:
        raise ValueError(f"{dataset.path}: no task with more than one instruction"
                         + (f" ({task} has one: {dataset.instructions[min(by_task[task])]!r})" if task else "")
                         + "; nothing to swap")
    episodes = [i for i, f in enumerate(files) if f["task"] in wanted]
    rows = torch.cat([torch.arange(int(dataset.starts[i]), int(dataset.starts[i] + dataset.lengths[i]))
                      for i in episodes])
    picked = rows[torch.randperm(len(rows), generator=generator)[:count]].sort().values
    return picked, {t: sorted(by_task[t]) for t in wanted}


def _other_instruction(dataset: EpisodeDataset, rows: torch.Tensor, ids_of_task: dict[str, list[int]],
                       generator: torch.Generator) -> torch.Tensor:
    """For each row, an instruction id of the same task other than its own, drawn uniformly."""
    files = dataset.manifest["files"]
    own = dataset.data.get("instruction_id")[rows].reshape(-1)
    episode = dataset.data.get("episode")[rows].reshape(-1)
    other = []
    for o, e in zip(own.tolist(), episode.tolist()):
        choices = [i for i in ids_of_task[files[e]["task"]] if i != o]
        other.append(choices[int(torch.randint(len(choices), (1,), generator=generator))])
    return torch.tensor(other)


def with_memory_rows(dataset: EpisodeDataset, sampled: TensorDictBase, tokenizer, schedule: MemorySchedule,
                      views) -> torch.Tensor:
    """Set each row's memory frames (``schedule`` over its episode, as the training sampler does) on ``sampled``
    and return a q̂ table [rows, V, D] holding ``tokenizer``'s q̂ of those frames (zeros elsewhere), for
    ``loss_batch(memory="cached")``."""
    index, mask = history_indices(sampled, dataset.starts, update_every=schedule.update_every,
                                  capacity=schedule.capacity, pin_first=schedule.pin_first)
    sampled.set(("history", "index"), index)
    sampled.set(("history", "mask"), mask)
    frames = index[mask].unique()
    images = torch.stack([dataset.data.get(v)[frames] for v in views], 1)  # [F, V, 3, H, W]
    with torch.no_grad():
        q_hat = torch.cat([tokenizer(chunk) for chunk in images.split(64)])  # [F, V, D]
    table = q_hat.new_zeros(len(dataset), *q_hat.shape[1:])
    table[frames] = q_hat
    return table


def instruction_use(policy_path: str, data: str, *, task: str | None = None, rows: int = 256,
                    seed: int = 0, batch_size: int = 32) -> dict:
    """Measure how much ``policy_path``'s action chunks depend on the instruction on rows of ``data``."""
    if rows < 1:
        raise ValueError(f"--rows {rows}: must be >= 1")
    policy, tokenizer, _ = load_checkpoint(policy_path)
    policy.eval()
    dataset = EpisodeDataset(data)
    unknown = sorted({w for text in dataset.instructions for w in words(text) if w not in policy.vocabulary.index})
    generator = torch.Generator().manual_seed(seed)
    picked, ids_of_task = _rows(dataset, task, rows, generator)
    other = _other_instruction(dataset, picked, ids_of_task, generator)
    views = [("observation", v) for v in policy.config.views]
    schedule = MemorySchedule.from_checkpoint(read_meta(policy_path)) if tokenizer is not None else None
    horizon = policy.config.chunk_size
    sums = {"relative_change": 0.0, "error_own": 0.0, "error_other": 0.0, "own_closer": 0.0}
    table = policy.vocabulary.encode_batch(dataset.instructions, policy.config.max_words)
    for index, other_ids in zip(picked.split(batch_size), other.split(batch_size)):
        sampled = dataset.data[index]
        sampled.set("index", index)
        q_hat = with_memory_rows(dataset, sampled, tokenizer, schedule, views) if tokenizer is not None else None
        batch = loss_batch(dataset.data, sampled, lengths=dataset.lengths, vocabulary=policy.vocabulary,
                           instructions=dataset.instructions, horizon=horizon, max_words=policy.config.max_words,
                           memory="none" if tokenizer is None else "cached", token_cache=q_hat, views=views,
                           target="expert")
        expert = batch.get(ACTION_CHUNK_KEY)  # the expert's chunk (target="expert")
        images = torch.stack([batch.get(v) for v in views], 1)
        state = batch.get(("observation", "state"))
        memory = policy.read_memory(batch)  # None without a tokenizer
        with torch.no_grad():
            own = policy.sample_chunk(images, state, batch.get(("language", "tokens")), memory)
            alt = policy.sample_chunk(images, state, table[other_ids], memory)
        error_own = (own - expert).abs().mean((1, 2))
        error_alt = (alt - expert).abs().mean((1, 2))
        sums["relative_change"] += float(((own - alt).flatten(1).norm(dim=1)
                                          / own.flatten(1).norm(dim=1).clamp_min(1e-8)).sum())
        sums["error_own"] += float(error_own.sum())
        sums["error_other"] += float(error_alt.sum())
        sums["own_closer"] += float((error_own < error_alt).float().sum())
    n = len(picked)
    return {"policy": str(policy_path), "data": str(data), "tasks": sorted(ids_of_task), "rows": n, "seed": seed,
            "memory": tokenizer is not None, **{k: v / n for k, v in sums.items()},
            **({"words_not_in_vocabulary": unknown} if unknown else {})}


def format_report(report: dict) -> str:
    return (f"{report['policy']} on {report['rows']} rows of {', '.join(report['tasks'])} "
            f"(memory {'on' if report['memory'] else 'off'}):\n"
            f"  relative change of the chunk with another instruction: {report['relative_change']:.3f}\n"
            f"  L1 to the expert's chunk: own instruction {report['error_own']:.4f}, "
            f"another {report['error_other']:.4f}; own closer in {100 * report['own_closer']:.0f}% of rows")


def run(args) -> dict:
    report = instruction_use(args.policy, args.data, task=args.task, rows=args.rows, seed=args.seed)
    print(format_report(report))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    return report
