"""Rows for offline training: ``OfflineSteps`` (the Trainer's "collector", one empty batch per
optimizer step) and ``training_buffer``, the TorchRL replay buffer the loss batches are sampled from:
``collectors.dataset.step_buffer`` over the cache's ``TensorStorage`` with its ``HistorySampler``
(dataset rows with their memory history, optionally prioritized by loss, sharded across data-parallel
ranks; the sampler's ``state_dict`` goes into the checkpoint)."""

from __future__ import annotations

from tensordict import TensorDict
from torchrl.data import TensorDictReplayBuffer

from ..collectors.dataset import EpisodeDataset, step_buffer
from .config import TrainConfig
from .ddp import Ranks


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


def training_buffer(cfg: TrainConfig, dataset: EpisodeDataset, capacity: int,
                    ranks: Ranks = Ranks()) -> TensorDictReplayBuffer:
    """The replay buffer of a run: ``step_buffer`` at the config's memory schedule (``capacity``: the
    stage's history slots, ``StageModel.capacity``), task exclusion, prioritized fraction and seed;
    under data parallelism this rank's shard. ``buffer.sample()`` gives the rows ``batches.loss_batch``
    reads, ``buffer.update_priority(index, loss)`` records their losses."""
    buffer = step_buffer(dataset, batch_size=cfg.data.batch_size, schedule=cfg.memory, capacity=capacity,
                         exclude_tasks=cfg.data.exclude_tasks, prioritized=cfg.data.prioritized, seed=cfg.run.seed)
    if ranks.distributed:
        buffer.sampler.shard(ranks.rank, ranks.world)
    return buffer


__all__ = ["OfflineSteps", "training_buffer"]
