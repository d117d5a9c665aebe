"""Stage 0/1/2 training on several processes or GPUs with ``torchrun`` and ``DistributedDataParallel``.

    torchrun --standalone --nproc_per_node 2 -m nativemem_rl.ddp --config configs/train/stage0.yaml key=value...

The stage, its loss, the row sampler, the loss batches and the LR schedule are the ones of
``nativemem_rl.training``; what differs is the loop around them. The process group is set up
from torchrun's environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``,
``MASTER_PORT``): NCCL on CUDA, gloo on CPU. The loss module is wrapped in
``DistributedDataParallel``, which averages the gradients of the trainable parameters over
ranks; every rank samples its own shard of rows (sampler seed ``run.seed + rank``), so one
optimizer step sees ``world_size * data.batch_size`` rows. Only rank 0 writes ``OUT/model``,
``OUT/logs/ddp_stageN.csv`` and ``OUT/result.json``. No mid-run checkpoints or resume here: use
``nativemem train`` for those.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import timedelta
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from .batches import loss_batch
from .checkpoint import save_checkpoint, weights_hash
from .train_config import TrainConfig, load_train_config
from .training import MODEL_DIR, StepSampler, build_stage, check_data_fits_model, lr_factor


def init_from_env(backend: str = "auto") -> tuple[int, int, torch.device]:
    """Join the process group torchrun describes; -> (rank, world size, this rank's device)."""
    missing = [k for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT") if k not in os.environ]
    if missing:
        raise RuntimeError(f"nativemem_rl.ddp: {missing} not set; start it with torchrun "
                           "(e.g. torchrun --standalone --nproc_per_node 2 -m nativemem_rl.ddp --config ...)")
    cuda = torch.cuda.is_available()
    backend = ("nccl" if cuda else "gloo") if backend == "auto" else backend
    local_rank = int(os.environ.get("LOCAL_RANK", 0))
    device = torch.device("cuda", local_rank) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    dist.init_process_group(backend, timeout=timedelta(minutes=10))
    return dist.get_rank(), dist.get_world_size(), device


def ddp_train(cfg: TrainConfig, *, given_model: dict | None = None) -> dict:
    """Train one stage on this rank of an initialised process group; returns this rank's summary."""
    from .collectors.dataset import EpisodeDataset

    rank, world = dist.get_rank(), dist.get_world_size()
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
    torch.set_num_threads(cfg.run.threads)
    out = Path(cfg.run.out)
    dataset = EpisodeDataset(cfg.data.cache)
    torch.manual_seed(cfg.run.seed)  # same initial weights everywhere (DDP also broadcasts rank 0's)
    stage = build_stage(cfg, dataset, given_model=given_model)
    check_data_fits_model(dataset, stage.policy.config)
    loss = stage.loss.to(device).train()
    model = DistributedDataParallel(loss, device_ids=[device.index] if device.type == "cuda" else None)
    o = cfg.optim
    optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=o.lr, weight_decay=o.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, warmup=o.warmup_steps, total=o.steps, min_ratio=o.min_lr_ratio))
    sampler = StepSampler(dataset, batch_size=cfg.data.batch_size, every=cfg.memory.update_every,
                          capacity=stage.capacity, exclude_tasks=cfg.data.exclude_tasks, seed=cfg.run.seed + rank,
                          pin_first=cfg.memory.pin_first)
    torch.manual_seed(cfg.run.seed + rank)  # flow-matching noise and times differ per rank too
    data, views = dataset.data, [("observation", v) for v in stage.policy.config.views]
    params = list(loss.trainable_parameters())
    losses, first_rows = [], None
    began = time.perf_counter()
    for step in range(1, o.steps + 1):
        rows = sampler.sample()
        if first_rows is None:
            first_rows = rows.get("index").tolist()
        batch = loss_batch(data, rows, lengths=dataset.lengths, vocabulary=stage.policy.vocabulary,
                           instructions=dataset.instructions, horizon=stage.policy.config.chunk_size,
                           max_words=stage.policy.config.max_words, memory=stage.memory,
                           token_cache=stage.token_cache, views=views).to(device)
        value = model(batch)["loss_action"]
        optimizer.zero_grad(set_to_none=True)
        value.backward()  # DDP all-reduces (averages) the gradients here
        if o.clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(params, o.clip_norm)
        optimizer.step()
        scheduler.step()
        mean = value.detach().clone()
        dist.all_reduce(mean)
        losses.append(float(mean) / world)
    seconds = time.perf_counter() - began
    summary = {"rank": rank, "world_size": world, "backend": dist.get_backend(), "stage": cfg.stage.stage,
               "steps": o.steps, "rows_per_step": world * cfg.data.batch_size, "seconds": round(seconds, 2),
               "steps_per_s": round(o.steps / seconds, 3) if seconds > 0 else None,
               "first_rows": first_rows, "weights_hash": weights_hash(stage.policy),
               "loss_first": losses[0], "loss_last": losses[-1]}
    if rank == 0:
        logs = out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        (logs / f"ddp_stage{cfg.stage.stage}.csv").write_text(
            "".join(f"{i},{v}\n" for i, v in enumerate(losses, start=1)))
        save_checkpoint(out / MODEL_DIR, stage.policy, stage.tokenizer,
                        extra={"train_config": cfg.to_dict(), "stage": cfg.stage.stage, "step": o.steps,
                               "total_steps": o.steps, "complete": True, "ddp_world_size": world,
                               "loss_recent": losses[-1]})
        (out / "result.json").write_text(json.dumps({**summary, "model": str(out / MODEL_DIR)}, indent=2))
    dist.barrier()
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="torchrun ... -m nativemem_rl.ddp", description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="configs/train/stage{0,1,2}.yaml")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. optim.lr=1e-4")
    parser.add_argument("--backend", default="auto", choices=["auto", "gloo", "nccl"],
                        help="auto: nccl with CUDA, else gloo")
    args = parser.parse_args(argv)
    cfg, raw = load_train_config(args.config, args.overrides)
    rank, world, device = init_from_env(args.backend)
    try:
        summary = ddp_train(cfg, given_model=raw.get("model"))
        # one line per rank: the weights hash shows the ranks ended identical. The ranks share stdout, and
        # print() writes text and newline separately, so another rank's line could land between them: one write.
        sys.stdout.flush()
        os.write(sys.stdout.fileno(), f"ddp rank {rank}/{world}: {json.dumps(summary)}\n".encode())
    finally:
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
