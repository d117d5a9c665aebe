"""Rows for offline training: ``OfflineSteps`` (the Trainer's "collector", one empty batch per
optimizer step) and ``StepSampler`` (dataset rows with their memory history, optionally prioritized by
loss, sharded across data-parallel ranks; its generator state goes into the checkpoint)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase


class OfflineSteps:
    """The Trainer's "collector" for offline training: one empty batch per remaining optimizer step."""

    init_random_frames = 0

    def __init__(self, start: int, total: int):
        self.start, self.total = start, total

    def __iter__(self):
        for _ in range(self.start, self.total):
            yield TensorDict({}, batch_size=[1])

    def set_seed(self, seed, static_seed=False):
        return seed

    def shutdown(self):
        pass

    def state_dict(self) -> dict:  # Trainer.state_dict() asks; the step count is the Trainer's own
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass


def _task_matches(task: str, names) -> bool:
    return any(task == n or task.split("-v")[0] == n.split("-v")[0] for n in names)


class StepSampler:
    """Single-step samples of an ``EpisodeDataset``, as ``step_buffer`` gives them (rows with
    ``"index"`` and ``("history", "index" | "mask")``), restricted to the episodes of allowed tasks and
    drawn from a generator whose state goes into the checkpoint.

    ``prioritized`` is the fraction of each batch drawn in proportion to each row's most recent loss
    (prioritized replay, without importance weights: the point is to see more of the rows the policy
    gets wrong, e.g. the few steps where only the image tells the action); the rest is uniform.
    Rows never sampled are drawn first (priority 1e3 until their first loss), so every row is visited."""

    def __init__(self, dataset, *, batch_size: int, every: int, capacity: int, exclude_tasks=(), seed: int = 0,
                 pin_first: bool = True, prioritized: float = 0.0):
        from ..collectors.dataset import history_indices

        self.dataset, self.batch_size, self.every, self.capacity = dataset, batch_size, every, capacity
        self.pin_first = pin_first
        self._history = history_indices
        keep = [i for i, f in enumerate(dataset.manifest["files"]) if not _task_matches(f["task"], exclude_tasks)]
        if not keep:
            raise ValueError(f"data.exclude_tasks {list(exclude_tasks)} leaves no episode in {dataset.path}")
        self.rows = torch.cat([torch.arange(int(dataset.starts[i]), int(dataset.starts[i] + dataset.lengths[i]))
                               for i in keep])
        self.seed = seed
        self.generator = torch.Generator().manual_seed(seed)
        self.prioritized = round(prioritized * batch_size)
        self.priority = torch.zeros(len(dataset))  # per storage row: 0 = never drawn (excluded task)
        self.priority[self.rows] = 1e3             # unseen rows come first

    def sample(self) -> TensorDictBase:
        pick = torch.randint(len(self.rows), (self.batch_size - self.prioritized,), generator=self.generator)
        if self.prioritized:
            by_loss = torch.multinomial(self.priority, self.prioritized, replacement=True, generator=self.generator)
        index = self.rows[pick] if not self.prioritized else torch.cat([by_loss, self.rows[pick]])
        rows = self.dataset.data[index]
        rows.set("index", index)
        h_index, h_mask = self._history(rows, self.dataset.starts, every=self.every, capacity=self.capacity,
                                        pin_first=self.pin_first)
        rows.set(("history", "index"), h_index)
        rows.set(("history", "mask"), h_mask)
        return rows

    def shard(self, rank: int, world: int) -> None:
        """Data-parallel rank ``rank`` of ``world``: draw only every ``world``-th allowed row (from the
        ``rank``-th) with its own generator (seed + rank), so the ranks see different rows."""
        rows = self.rows[rank::world]
        if not len(rows):
            raise ValueError(f"{len(self.rows)} rows of {self.dataset.path} cannot be shared by {world} ranks")
        self.priority[self.rows] = 0.0
        self.rows = rows
        self.priority[rows] = 1e3
        self.generator.manual_seed(self.seed + rank)

    def state_dict(self) -> dict:
        return {"rng": self.generator.get_state(), "priority": self.priority}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["rng"])
        saved = state.get("priority")
        if saved is not None and saved.shape == self.priority.shape:  # else: an older per-row layout
            self.priority = saved

    def update_priority(self, index: torch.Tensor, loss: torch.Tensor) -> None:
        """Rows at storage ``index`` had per-sample ``loss`` (rows never sampled keep priority 1e3)."""
        self.priority[index] = loss.detach().float().clamp(1e-3, 1e2)


__all__ = ["OfflineSteps", "StepSampler"]
