"""Stage 0/1/2 training on ``torchrl.trainers.Trainer``.

Trainer is collector-centric: it iterates a collector, and for every collected
batch runs ``optim_steps_per_batch`` optimisation steps whose sub-batches come
from ``process_optim_batch`` hooks (``ReplayBufferTrainer.sample`` in TorchRL's
own recipes). Behaviour cloning here is offline, so the "collector" is
``OfflineSteps``: one empty batch per optimizer step, counted as one frame. A
replay-buffer-style hook then samples dataset rows and turns them into the
stage's loss input, exactly where TorchRL's offline recipes sample their
buffer. Frames therefore equal optimizer steps, which is what the progress
bar, ``log_interval`` and the checkpoint interval count.

Hooks registered (``Trainer.register_op``):

- ``process_optim_batch``: rows of the run's TorchRL replay buffer (``sampler.training_buffer``:
  ``step_buffer``'s ``TensorDictReplayBuffer`` over the cache's ``TensorStorage``, its ``HistorySampler``
  adding each row's memory history) -> ``batches.loss_batch``
- the optimizer step: ``stepper.GuardedStepper``, TorchRL's ``DefaultOptimizationStepper`` (gradient
  clipping at ``optim.clip_norm``) that drops a step whose loss or gradient is NaN/inf and stops the run
  after ``optim.max_nonfinite_steps`` of them, naming the step, the loss terms and the dataset rows
- ``post_optim`` (only after a step that was applied): the learning-rate schedule (linear warm-up, cosine decay), and with
  ``optim.ema_decay`` the exponential moving average of the weights (``torch.optim.swa_utils``'
  ``AveragedModel``): ``out/model`` and the periodic evaluation use the average, the step
  checkpoints keep the raw weights and the average's state for an exact resume
- ``post_optim_complete_log``: loss, grad norm, lr, steps/s -> CSV (and
  TensorBoard if installed) and the progress bar
- ``post_steps``: checkpoint every ``run.checkpoint_every`` steps, and the
  periodic evaluation callable (``evaluate(policy, tokenizer, step) -> dict``)

A checkpoint is ``checkpoint.save_checkpoint`` (safetensors + JSON, with the
resolved ``TrainConfig`` in ``extra``) plus ``trainer_state.pt``: ``Trainer.state_dict()`` (its
counters, the optimizer and the modules registered with ``Trainer.register_module``: schedule,
loss log, weight average) without the weights, and each rank's RNG and sampler state; all plain
tensors and dicts, read back with ``torch.load(weights_only=True)`` and restored with
``Trainer.load_state_dict``, so a resumed run continues with bit-identical losses.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the same loop runs data-parallel (see ``ddp``): the loss
module is wrapped in ``DistributedDataParallel`` (gloo on CPU, NCCL on CUDA), each rank samples its
own shard of the rows (``HistorySampler.shard``), the logged losses are the mean over ranks, and only
rank 0 writes checkpoints, logs and ``result.json``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torchrl.trainers import Trainer

from ..model.checkpoint import read_meta, weights_hash, weights_sha256
from .batches import augment, loss_batch
from .checkpointing import MODEL_DIR, Checkpointer, completed_model, latest_checkpoint
from .config import TrainConfig
from .data_checks import check_data_fits_model
from .grounding import add_grounding_queries
from .recall import add_recall_columns
from .ddp import Ranks, gather, process_group
from .hooks import Evaluate, Loggers, PeriodicEvaluation, TrainLog, lr_factor
from .losses import PER_SAMPLE_KEY
from .resume import resume_state
from .sampler import OfflineSteps, training_buffer
from .stages import build_stage, weight_average
from .stepper import GuardedStepper
from ..collectors.disk import write_text


def train(cfg: TrainConfig, *, evaluate: Evaluate | None = None, given_model: dict | None = None,
          stop_after: int | None = None) -> dict:
    """Run (or resume) one stage; returns the result dict also written to ``run.out/result.json``.

    Under torchrun every rank runs this (data-parallel, see the module doc); each returns the result,
    rank 0 writes it. ``stop_after`` ends the run early after that many total steps, as a kill would
    (used by tests)."""
    with process_group(cfg.run.device) as (ranks, device):
        return _train(cfg, ranks, device, evaluate=evaluate, given_model=given_model, stop_after=stop_after)


def _train(cfg: TrainConfig, ranks: Ranks, rank_device: torch.device | None, *, evaluate: Evaluate | None,
           given_model: dict | None, stop_after: int | None) -> dict:
    from ..collectors.dataset import EpisodeDataset, trained_on
    from ..collectors.folder_lock import lock_folder

    out = Path(cfg.run.out)
    # one writer per folder: rank 0 alone writes (the other ranks of its own run would refuse as a second writer)
    _lock = lock_folder(out, f"nativemem train stage {cfg.stage.stage}") if ranks.main else None  # noqa: F841
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.run.threads)
    try:
        dataset = EpisodeDataset(cfg.data.cache)
        resume_from = latest_checkpoint(out) if cfg.run.resume else None
        state = resume_state(cfg, resume_from, ranks) if resume_from is not None else None
        torch.manual_seed(cfg.run.seed)  # the same initial weights on every rank
        stage = build_stage(cfg, dataset, resume_from=resume_from, given_model=given_model)
        check_data_fits_model(dataset, stage.policy.config, cfg.data.target)
        start = state["step"] if state else 0
        if start >= cfg.optim.steps and completed_model(out):
            return json.loads((out / "result.json").read_text()) if (out / "result.json").is_file() else {
                "out": str(out), "model": str(out / MODEL_DIR), "steps": start, "skipped": True}
        if ranks.distributed:
            torch.manual_seed(cfg.run.seed + ranks.rank)  # flow-matching noise and times differ per rank

        device = rank_device or torch.device("cuda" if cfg.run.device == "auto" and torch.cuda.is_available()
                                             else "cpu" if cfg.run.device == "auto" else cfg.run.device)
        loss = stage.loss.to(device).train()  # batches are assembled on the CPU, then moved
        optimizer = torch.optim.AdamW(loss.trainable_parameters(), lr=cfg.optim.lr,
                                      weight_decay=cfg.optim.weight_decay)
        o = cfg.optim
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda s: lr_factor(s, warmup=o.warmup_steps, total=o.steps, min_ratio=o.min_lr_ratio))
        buffer = training_buffer(cfg, dataset, stage.capacity, ranks)
        sampler = buffer.sampler
        loggers = Loggers(out / "logs", f"stage{cfg.stage.stage}", cfg.run.tensorboard) if ranks.main else None
        total = cfg.optim.steps if stop_after is None else min(cfg.optim.steps, stop_after)
        last = {}
        stepper = GuardedStepper(o.max_nonfinite_steps, rows=lambda: last.get("index"))
        module = loss
        if ranks.distributed:  # averages the trainable parameters' gradients over the ranks in backward()
            module = torch.nn.parallel.DistributedDataParallel(
                loss, device_ids=[device.index] if device.type == "cuda" else None)
        trainer = Trainer(collector=OfflineSteps(start, total), total_frames=total, frame_skip=1,
                          optim_steps_per_batch=1, loss_module=module, optimizer=optimizer,
                          optimization_stepper=stepper, logger=loggers,
                          clip_grad_norm=True, clip_norm=o.clip_norm if o.clip_norm > 0 else None,
                          progress_bar=cfg.run.progress and ranks.main, log_interval=cfg.run.log_every - 1,
                          auto_log_optim_steps=False)
        log = TrainLog(trainer, optimizer, cfg.run.log_every)
        average = weight_average(stage, o.ema_decay) if o.ema_decay > 0 else None
        # the Trainer's state_dict() holds its counters, the optimizer and these (see Checkpointer.save)
        trainer.register_module("scheduler", scheduler)
        trainer.register_module("log", log)
        if average is not None:
            trainer.register_module("average", average)
        if state:
            trainer.load_state_dict({**state["trainer"], "loss_module": module.state_dict()})
            mine = state["ranks"][ranks.rank]
            torch.set_rng_state(mine["torch_rng"])
            sampler.load_state_dict(mine["sampler"])
            if loggers is not None:
                loggers.truncate_after(start)

        data, views = dataset.data, [("observation", v) for v in stage.policy.config.views]

        # stage 1 tokenizes the current frame again among its history frames (unshifted): no augmentation
        vla_trains = stage.memory != "frames"
        shift = cfg.data.shift if vla_trains else 0
        state_dropout = cfg.data.state_dropout if vla_trains else 0.0

        def sample_loss_batch(_batch: TensorDictBase) -> TensorDictBase:
            rows = buffer.sample()
            last["index"] = rows.get("index")
            last.setdefault("first_rows", last["index"].tolist())
            batch = loss_batch(data, rows, lengths=dataset.lengths, vocabulary=stage.policy.vocabulary,
                               instructions=dataset.instructions, horizon=stage.policy.config.chunk_size,
                               max_words=stage.policy.config.max_words, memory=stage.memory,
                               token_cache=stage.token_cache, views=views, target=cfg.data.target)
            if stage.referents is not None:
                add_grounding_queries(batch, rows.get("episode").reshape(-1), stage.referents, sampler.generator)
            if stage.recalls is not None:
                add_recall_columns(batch, rows.get("episode").reshape(-1), stage.recalls)
            last["batch"] = augment(batch, views, shift=shift, state_dropout=state_dropout,
                                    generator=sampler.generator).to(device)
            return last["batch"]

        modules = stage.modules()

        def after_step() -> None:
            """Schedule, priorities and weight average move only with a step that reached the weights."""
            if stepper.skipped:
                return
            scheduler.step()
            if sampler.prioritized:  # the loss wrote each sample's loss into the batch it was given
                buffer.update_priority(last["index"], last["batch"].get(PER_SAMPLE_KEY).cpu())
            if average is not None:
                average.update_parameters(modules)

        extra = read_meta(resume_from).get("extra", {}) if resume_from else None
        before = {k: extra.get(k) for k in ("train_seconds", "train_cpu_seconds")} if extra is not None else None
        # the start's weights as first loaded: a resume keeps what its checkpoint recorded (none for an older
        # one), as the start's folder may hold another model by now or be gone
        init_sha256 = (extra.get("init_sha256") if extra is not None
                       else weights_sha256(read_meta(cfg.stage.init)) if cfg.stage.init else None)
        checkpointer = Checkpointer(trainer, cfg, stage, sampler, log, average, ranks, before,
                                    dataset=trained_on(dataset.manifest, cfg.data.exclude_tasks),
                                    init_sha256=init_sha256)
        trainer.register_op("process_optim_batch", sample_loss_batch)
        trainer.register_op("post_optim", after_step)
        trainer.register_op("post_optim_complete_log", log)
        trainer.register_op("post_steps", checkpointer)
        evaluation = None
        if evaluate is not None and cfg.run.eval_every and ranks.main:
            evaluation = PeriodicEvaluation(trainer, stage, evaluate, cfg.run.eval_every, average)
            trainer.register_op("post_steps", evaluation)
        began = time.perf_counter()
        try:
            trainer.train()
        finally:
            pbar = getattr(trainer, "_pbar", None)  # Trainer opens a tqdm bar and leaves it open
            if pbar is not None:
                pbar.close()
        seconds = time.perf_counter() - began
        steps_now = trainer.collected_frames - start
        losses = [v for _, v in log.losses]
        head = losses[:cfg.run.log_every]
        tail = losses[-cfg.run.log_every:]
        per_rank = gather({"rank": ranks.rank, "first_rows": last.get("first_rows"),
                           "weights_hash": weights_hash(stage.policy)})
        result = {"stage": cfg.stage.stage, "out": str(out), "steps": trainer.collected_frames,
                  "total_steps": cfg.optim.steps, "resumed_from": str(resume_from) if resume_from else None,
                  "steps_this_run": steps_now, "seconds": round(seconds, 2), "ema_decay": o.ema_decay,
                  "steps_per_s": round(steps_now / seconds, 3) if seconds > 0 else None,
                  "loss_first": sum(head) / len(head) if head else None,
                  "loss_last": sum(tail) / len(tail) if tail else None,
                  "trainable_parameters": sum(p.numel() for p in loss.trainable_parameters()),
                  "rank": ranks.rank, "world_size": ranks.world, "backend": dist.get_backend() if ranks.distributed
                  else None, "rows_per_step": ranks.world * cfg.data.batch_size,
                  "ranks": per_rank if ranks.distributed else None,
                  "checkpoints": checkpointer.saved, "logs": str(out / "logs" / f"stage{cfg.stage.stage}" / "scalars"),
                  "tensorboard": str(loggers.tensorboard_dir) if loggers and loggers.tensorboard_dir else None,
                  "model": str(out / MODEL_DIR) if completed_model(out) else None,
                  "evaluations": evaluation.results if evaluation else [], **stage.info}
        if ranks.main:
            write_text(out / "result.json", json.dumps(result, indent=2))
        result["losses"] = log.losses
        return result
    finally:
        torch.set_num_threads(threads)


__all__ = ["train"]
