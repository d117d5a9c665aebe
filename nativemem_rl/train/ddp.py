"""Data-parallel training is a mode of ``nativemem train``, not a loop of its own.

    torchrun --standalone --nproc_per_node 2 -m nativemem_rl.cli train --config configs/train/stage0.yaml key=value...

``training.train`` sees torchrun's ``WORLD_SIZE``/``RANK`` and calls ``process_group`` here: the process
group is set up from torchrun's environment (NCCL on CUDA, gloo on CPU; ``run.device`` picks
``cuda:LOCAL_RANK``), the loss module is wrapped in ``DistributedDataParallel`` and each rank samples
its own shard of the rows; only rank 0 writes checkpoints, logs and ``result.json``. Every data, stage
and optimizer option of the single-process trainer applies unchanged.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

TORCHRUN_KEYS = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


@dataclass(frozen=True)
class Ranks:
    """Where this process stands: rank ``rank`` of ``world`` (world 1: plain single-process training)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        """The rank that writes checkpoints, logs and results."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world > 1


def launched_by_torchrun() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def init_from_env(backend: str = "auto") -> tuple[int, int, torch.device]:
    """Join the process group torchrun describes; -> (rank, world size, this rank's device)."""
    missing = [k for k in TORCHRUN_KEYS if k not in os.environ]
    if missing:
        raise RuntimeError(f"distributed training: {missing} not set; start it with torchrun (e.g. torchrun "
                           "--standalone --nproc_per_node 2 -m nativemem_rl.cli train --config ...)")
    cuda = torch.cuda.is_available()
    backend = ("nccl" if cuda else "gloo") if backend == "auto" else backend
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    device = torch.device("cuda", local_rank) if backend == "nccl" else torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend, timeout=timedelta(minutes=10))
    return dist.get_rank(), dist.get_world_size(), device


@contextlib.contextmanager
def process_group(device: str = "auto"):
    """Yield ``(Ranks, device or None)``: under torchrun the joined process group (left again on exit) and
    this rank's device; otherwise ``Ranks()`` and None (the caller's ``run.device`` applies)."""
    if not launched_by_torchrun():
        yield Ranks(), None
        return
    if dist.is_initialized():  # someone else owns the group
        yield Ranks(dist.get_rank(), dist.get_world_size()), None
        return
    backend = "gloo" if device == "cpu" or not torch.cuda.is_available() else "nccl"
    rank, world, here = init_from_env(backend)
    try:
        yield Ranks(rank, world), here
    finally:
        dist.destroy_process_group()


def gather(value) -> list:
    """``value`` of every rank, in rank order (just ``[value]`` without a process group)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return [value]
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, value)
    return out
