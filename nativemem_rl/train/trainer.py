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

- ``process_optim_batch``: ``StepSampler`` rows -> ``batches.loss_batch``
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
own shard of the rows (``StepSampler.shard``), the logged losses are the mean over ranks, and only
rank 0 writes checkpoints, logs and ``result.json``.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.trainers import Trainer

from .batches import augment, loss_batch
from .checkpoint import CheckpointError, load_checkpoint, read_meta, save_checkpoint, weights_hash
from .config import NativeMemConfig
from .ddp import Ranks, gather, process_group
from .language import Vocabulary
from .losses import PER_SAMPLE_KEY, ActionLoss, Stage1MemoryLoss, Stage2FinetuneLoss
from .memory_tokenizer import MemoryTokenizer
from .policy import NativeMemPolicy
from .schedule import upgrade_train_config
from .stepper import GuardedStepper
from .token_cache import cache_path, read_token_cache
from .train_config import TrainConfig

STATE_FILE = "trainer_state.pt"
STATE_VERSION = 2  # 1: the counters written by hand (read still, see load_trainer_state)
MODEL_DIR = "model"  # the finished stage: out/model (a plain model checkpoint)

Evaluate = Callable[[NativeMemPolicy, "MemoryTokenizer | None", int], dict]


# -- data ------------------------------------------------------------------------------------------------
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
        from .collectors.dataset import history_indices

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


def check_data_fits_model(dataset, model: NativeMemConfig, target: str = "action") -> None:
    data = dataset.data
    if target == "expert" and ("expert", "action") not in data.keys(include_nested=True):
        raise ValueError(f"data.target=expert but {dataset.path} has no expert labels: collect with "
                         "--expert-labels (every episode of the folder needs them)")
    for view in model.views:
        key = ("observation", view)
        if key not in data.keys(include_nested=True):
            raise ValueError(f"model.views: dataset {dataset.path} has no {view!r} images")
        side = data.get(key).shape[-1]
        if side != model.image_size:
            raise ValueError(f"model.image_size is {model.image_size} but {dataset.path} has {side}x{side} images")
    state = data.get(("observation", "state")).shape[-1]
    if state != model.state_dim:
        raise ValueError(f"model.state_dim is {model.state_dim} but {dataset.path} has state size {state}")
    action = data.get("action").shape[-1]
    if action != model.action_dim:
        raise ValueError(f"model.action_dim is {model.action_dim} but {dataset.path} has action size {action}")


def scene_labels_of(dataset, scene_weight: float) -> torch.Tensor | None:
    """The cache's ("label", "scene") rows [N, K] when the stage trains the scene read-out, else None."""
    if not scene_weight:
        return None
    key = ("label", "scene")
    if key not in dataset.data.keys(include_nested=True):
        raise ValueError(f"stage.scene_weight={scene_weight} but {dataset.path} has no scene labels {key!r}: its "
                         "episodes were collected before collection recorded them (or not by every episode); "
                         "collect them again")
    return dataset.data.get(key)[:].float()


def scene_statistics(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-label mean and std over the rows, NaN (a task without that label) skipped."""
    mean = labels.nanmean(0)
    return mean, (labels - mean).square().nanmean(0).sqrt()


# -- learning rate ---------------------------------------------------------------------------------------
def lr_factor(step: int, *, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warm-up to 1 over ``warmup`` steps, then cosine decay to ``min_ratio`` at ``total``."""
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# -- logging ---------------------------------------------------------------------------------------------
class Loggers:
    """TorchRL's CSVLogger, plus its TensorboardLogger (``run.tensorboard``, on by default; tensorboard is
    a dependency of the package); Trainer calls ``log_scalar`` on whatever logger it holds."""

    def __init__(self, log_dir: Path, exp_name: str, tensorboard: bool):
        from torchrl.record.loggers.csv import CSVLogger

        self.loggers = [CSVLogger(exp_name=exp_name, log_dir=str(log_dir))]
        self.csv_dir = log_dir / exp_name / "scalars"
        self.tensorboard_dir = None
        if tensorboard:
            try:
                import tensorboard  # noqa: F401
            except ImportError as err:
                raise ImportError("run.tensorboard=true but the tensorboard package is not installed: "
                                  "pip install tensorboard, or set run.tensorboard=false") from err
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            logger = TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir / "tensorboard"))
            self.tensorboard_dir = Path(logger.log_dir)
            self.loggers.append(logger)

    def log_scalar(self, name, value, step=None):
        for logger in self.loggers:
            logger.log_scalar(name, float(value), step=step)

    def truncate_after(self, step: int) -> None:
        """On resume: drop CSV rows logged after the checkpoint (they will be logged again)."""
        for path in self.csv_dir.glob("*.csv"):
            rows = [r for r in path.read_text().splitlines() if r and int(float(r.split(",")[0])) <= step]
            path.write_text("".join(r + "\n" for r in rows))


class TrainLog:
    """``post_optim_complete_log`` hook: per-step losses kept here; every ``log_every`` steps the loss,
    grad norm, lr and steps/s go to the loggers and the progress bar."""

    def __init__(self, trainer: Trainer, optimizer, log_every: int):
        self.trainer, self.optimizer, self.log_every = trainer, optimizer, log_every
        self.losses: list[tuple[int, float]] = []
        self._mark = (None, time.perf_counter())

    def state_dict(self) -> dict:  # a module of the Trainer: its state goes into trainer_state.pt
        return {"losses": torch.tensor(self.losses, dtype=torch.float64).reshape(-1, 2)}

    def load_state_dict(self, state: dict) -> None:
        self.losses = [(int(s), float(v)) for s, v in state["losses"].tolist()]

    def __call__(self, optim_steps: int, average_losses: TensorDictBase | None):
        step = self.trainer.collected_frames
        loss = float(average_losses["loss_action"])
        self.losses.append((step, loss))
        last_step, last_time = self._mark
        now = time.perf_counter()
        out = {"loss_action": loss, "grad_norm": float(average_losses.get("grad_norm", torch.tensor(0.0))),
               "lr": self.optimizer.param_groups[0]["lr"], "log_pbar": True}
        for key in ("loss_scene", "loss_progress"):
            if key in average_losses.keys():
                out[key] = float(average_losses[key])
        if last_step is None:
            self._mark = (step, now)
        elif step - last_step >= self.log_every:
            self.steps_per_s = (step - last_step) / (now - last_time)
            self._mark = (step, now)
        if hasattr(self, "steps_per_s"):
            out["steps_per_s"] = self.steps_per_s
        return out


# -- the stages ------------------------------------------------------------------------------------------
@dataclass
class StageModel:
    loss: torch.nn.Module
    policy: NativeMemPolicy
    tokenizer: MemoryTokenizer | None
    memory: str                     # loss_batch memory mode: none | frames | cached
    capacity: int                   # history slots sampled per row
    token_cache: torch.Tensor | None = None
    info: dict = field(default_factory=dict)

    def modules(self) -> torch.nn.ModuleDict:
        parts = {"policy": self.policy}
        if self.tokenizer is not None:
            parts["tokenizer"] = self.tokenizer
        return torch.nn.ModuleDict(parts)


def weight_average(stage: StageModel, decay: float) -> AveragedModel:
    """An EMA copy of the stage's policy and tokenizer: ``update_parameters(stage.modules())`` after each
    optimizer step. Frozen weights stay bit-identical (lerp of equal tensors), so stage 2's tokenizer keeps
    the hash its q̂ cache names. Parameters only: the buffers (scene statistics) are constants of the stage."""
    average = AveragedModel(stage.modules(), multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=False)
    return average.eval()  # it is only ever run for evaluation


def _model_matches(given: dict, model: NativeMemConfig, source: str) -> None:
    saved = model.to_dict()
    for key, value in (given or {}).items():
        value = list(value) if isinstance(value, tuple) else value
        if key in saved and saved[key] != value:
            raise ValueError(f"model.{key}={value!r} but the checkpoint {source} has {saved[key]!r} "
                             "(a stage started from a checkpoint keeps its model)")


def build_stage(cfg: TrainConfig, dataset, *, resume_from: Path | None = None,
                given_model: dict | None = None) -> StageModel:
    stage = cfg.stage.stage
    weight = cfg.stage.scene_weight if stage != 1 else 0.0
    labels = scene_labels_of(dataset, weight)
    if resume_from is not None:
        policy, tokenizer, _ = load_checkpoint(resume_from)
    elif stage == 0 and not cfg.stage.init:
        if labels is not None:
            if cfg.model.scene_dim not in (0, labels.shape[-1]):
                raise ValueError(f"model.scene_dim={cfg.model.scene_dim} but {dataset.path} has "
                                 f"{labels.shape[-1]} scene labels per step (leave it 0 to size it from the data)")
            cfg.model.scene_dim = labels.shape[-1]
        policy = NativeMemPolicy(cfg.model, Vocabulary.from_instructions(dataset.instructions))
        if labels is not None:
            policy.set_scene_statistics(*scene_statistics(labels))
        tokenizer = None
    else:
        policy, tokenizer, _ = load_checkpoint(cfg.stage.init)
        if stage == 0 and tokenizer is not None:
            raise CheckpointError(f"stage.init {cfg.stage.init} holds a memory tokenizer; stage 0 continues a "
                                  "memory-free (stage 0) checkpoint")
        _model_matches(given_model, policy.config, cfg.stage.init)
        if stage == 1:
            # the VLA of stage 0 is frozen; E_mem starts as its encoder, W_mem as its own projection
            tokenizer = MemoryTokenizer.from_policy(policy)
            policy.init_memory_projection()
            if cfg.stage.progress_weight and not policy.config.progress_classes:
                policy.add_progress_head(int(dataset.data.get(("next", "stage")).max()) + 1)
        elif stage == 2 and tokenizer is None:
            raise CheckpointError(f"stage.init {cfg.stage.init} holds no memory tokenizer; stage 2 starts from "
                                  "a stage 1 checkpoint")
    cfg.model = policy.config
    if labels is not None and labels.shape[-1] != policy.config.scene_dim:
        raise ValueError(f"stage.scene_weight={weight}: {dataset.path} has {labels.shape[-1]} scene labels per step "
                         f"but the policy reads out {policy.config.scene_dim} (model.scene_dim; stage 2 needs a "
                         "stage 0 trained with stage.scene_weight > 0 on data of the same tasks)")
    if stage == 0:
        loss = ActionLoss(policy, train_vision=cfg.stage.train_vision, scene_weight=weight)
        return StageModel(loss, policy, None, "none", 1)
    if stage == 1:
        loss = Stage1MemoryLoss(policy, tokenizer, train_vla=cfg.stage.train_vla,
                                progress_weight=cfg.stage.progress_weight)
        return StageModel(loss, policy, tokenizer, "frames", cfg.data.window + 1)
    digest = weights_hash(tokenizer)
    path = Path(cfg.stage.token_cache) if cfg.stage.token_cache else cache_path(cfg.data.cache, digest)
    tokens, info = read_token_cache(path, cfg.data.cache, expect_hash=digest)
    if tokens.shape[0] != len(dataset) or tokens.shape[1] != len(policy.config.views):
        raise ValueError(f"token cache {path} has shape {list(tokens.shape)}, the dataset has {len(dataset)} rows "
                         f"and the model {len(policy.config.views)} views")
    loss = Stage2FinetuneLoss(policy, tokenizer, train_vision=cfg.stage.train_vision, scene_weight=weight,
                              progress_weight=cfg.stage.progress_weight)
    return StageModel(loss, policy, tokenizer, "cached", cfg.memory.capacity, tokens, {"token_cache": str(path), **info})


# -- checkpoints -----------------------------------------------------------------------------------------
def checkpoint_dir(out: Path, step: int) -> Path:
    return out / "checkpoints" / f"step_{step:07d}"


def latest_checkpoint(out: str | Path) -> Path | None:
    folders = sorted((Path(out) / "checkpoints").glob("step_*"))
    for folder in reversed(folders):
        if (folder / STATE_FILE).is_file() and (folder / "config.json").is_file():
            return folder
    return None


def completed_model(out: str | Path) -> Path | None:
    """out/model if it is a readable checkpoint of a finished run (the pipeline's "output is valid")."""
    folder = Path(out) / MODEL_DIR
    try:
        meta = read_meta(folder)
    except CheckpointError:
        return None
    extra = meta.get("extra", {})
    return folder if extra.get("complete") and (folder / "model.safetensors").is_file() else None


def _comparable(config: dict) -> dict:
    out = {k: v for k, v in config.items() if k != "run"}
    # more steps, or more patience with non-finite steps, continue the same run
    out["optim"] = {k: v for k, v in out["optim"].items() if k not in ("steps", "max_nonfinite_steps")}
    return out


def _first_difference(a: dict, b: dict, prefix="") -> str | None:
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            found = _first_difference(x, y, f"{prefix}{key}.")
            if found:
                return found
        elif x != y:
            return f"{prefix}{key} ({y!r} in the checkpoint, {x!r} now)"
    return None


class Checkpointer:
    """``post_steps`` hook: every ``checkpoint_every`` steps and at the last one, write a checkpoint.

    Every rank calls it (each rank's RNG and sampler state are gathered); rank 0 alone writes."""

    def __init__(self, trainer: Trainer, cfg: TrainConfig, stage: StageModel, sampler: StepSampler,
                 log: TrainLog, average: AveragedModel | None = None, ranks: Ranks = Ranks()):
        self.trainer, self.cfg, self.stage, self.average, self.ranks = trainer, cfg, stage, average, ranks
        self.sampler, self.log = sampler, log
        self.out = Path(cfg.run.out)
        self.saved: list[str] = []

    def __call__(self):
        step = self.trainer.collected_frames
        if step % self.cfg.run.checkpoint_every == 0 or step == self.cfg.optim.steps:
            self.save(step)

    def extra(self, step: int) -> dict:
        recent = [loss for _, loss in self.log.losses[-self.cfg.run.log_every:]]
        return {"train_config": self.cfg.to_dict(), "stage": self.cfg.stage.stage, "step": step,
                "total_steps": self.cfg.optim.steps, "complete": step >= self.cfg.optim.steps,
                "loss_recent": sum(recent) / len(recent) if recent else None,
                "tokenizer_hash": weights_hash(self.stage.tokenizer) if self.stage.tokenizer is not None else None,
                **({"token_cache": self.stage.info.get("token_cache")} if self.stage.memory == "cached" else {})}

    def save(self, step: int) -> Path:
        folder = checkpoint_dir(self.out, step)
        ranks = gather({"torch_rng": torch.get_rng_state(), "sampler": self.sampler.state_dict()})
        if not self.ranks.main:
            return folder
        weights = {"weights": "raw"} if self.average is not None else {}
        save_checkpoint(folder, self.stage.policy, self.stage.tokenizer, extra={**self.extra(step), **weights})
        trainer = self.trainer.state_dict()
        trainer.pop("loss_module")  # the weights are model.safetensors
        state = {"version": STATE_VERSION, "step": step, "world_size": self.ranks.world, "trainer": trainer,
                 "ranks": ranks}
        tmp = folder / f".{STATE_FILE}.tmp"
        torch.save(state, tmp)
        tmp.replace(folder / STATE_FILE)
        self.saved.append(str(folder))
        for old in sorted((self.out / "checkpoints").glob("step_*"))[:-self.cfg.run.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        if step >= self.cfg.optim.steps:
            final = self.out / MODEL_DIR
            shutil.rmtree(final, ignore_errors=True)
            policy, tokenizer = evaluated_weights(self.stage, self.average)
            weights = {"weights": "ema", "ema_decay": self.cfg.optim.ema_decay} if self.average is not None else {}
            save_checkpoint(final, policy, tokenizer, extra={**self.extra(step), **weights})
        return folder


def evaluated_weights(stage: StageModel, average: AveragedModel | None):
    """(policy, tokenizer) that the stage's output stands for: the moving average if one is kept."""
    if average is None:
        return stage.policy, stage.tokenizer
    modules = average.module
    return modules["policy"], modules["tokenizer"] if "tokenizer" in modules else None


def load_trainer_state(folder: Path) -> dict:
    """``trainer_state.pt`` of a checkpoint folder, in the current layout (version 1 is converted)."""
    state = torch.load(folder / STATE_FILE, weights_only=True)  # plain tensors and dicts only
    if state.get("version") == 1:
        return _state_from_version_1(state)
    if state.get("version") != STATE_VERSION:
        raise CheckpointError(f"{folder / STATE_FILE}: trainer state version {state.get('version')!r}, "
                              f"this code reads {STATE_VERSION} (and 1)")
    return state


def _state_from_version_1(state: dict) -> dict:
    """Version 1 kept the Trainer's counters and the modules' states side by side, single-process only."""
    step = state["step"]
    trainer = {"collector": {}, "optimizer": state["optimizer"], "optimization_stepper": {},
               "state": {"collected_frames": step, "_last_log": dict(state["last_log"]), "_last_save": 0,
                         "_optim_count": step},
               "scheduler": state["scheduler"], "log": {"losses": state["losses"]}}
    if "average" in state:
        trainer["average"] = state["average"]
    sampler = {"rng": state["sampler_rng"], "priority": state.get("sampler_priority")}
    return {"version": STATE_VERSION, "step": step, "world_size": 1, "trainer": trainer,
            "ranks": [{"torch_rng": state["torch_rng"], "sampler": sampler}]}


class PeriodicEvaluation:
    """``post_steps`` hook: call ``evaluate(policy, tokenizer, step)`` every ``eval_every`` steps; its
    scalars are logged as ``eval/<name>``. The periodic evaluation (``run.eval_every``) runs the evaluator here."""

    def __init__(self, trainer: Trainer, stage: StageModel, evaluate: Evaluate, every: int,
                 average: AveragedModel | None = None):  # rank 0 only
        self.trainer, self.stage, self.evaluate, self.every, self.average = trainer, stage, evaluate, every, average
        self.results: list[dict] = []

    def __call__(self):
        step = self.trainer.collected_frames
        if step % self.every:
            return
        loss = self.stage.loss
        loss.eval()
        try:
            result = self.evaluate(*evaluated_weights(self.stage, self.average), step) or {}
        finally:
            loss.train()
        self.results.append({"step": step, **result})
        if self.trainer.logger is not None:
            for name, value in result.items():
                if isinstance(value, (int, float)):
                    self.trainer.logger.log_scalar(f"eval/{name}", value, step=step)


# -- the entry point -------------------------------------------------------------------------------------
def train(cfg: TrainConfig, *, evaluate: Evaluate | None = None, given_model: dict | None = None,
          stop_after: int | None = None) -> dict:
    """Run (or resume) one stage; returns the result dict also written to ``run.out/result.json``.

    Under torchrun every rank runs this (data-parallel, see the module doc); each returns the result,
    rank 0 writes it. ``stop_after`` ends the run early after that many total steps, as a kill would
    (used by tests)."""
    with process_group(cfg.run.device) as (ranks, device):
        return _train(cfg, ranks, device, evaluate=evaluate, given_model=given_model, stop_after=stop_after)


def _resume_state(cfg: TrainConfig, resume_from: Path, ranks: Ranks) -> dict:
    """The trainer state of ``resume_from`` after checking it was written by this config and world size."""
    saved = read_meta(resume_from)["extra"].get("train_config", {})
    if saved:  # fields added since that checkpoint was written compare at their defaults
        saved = TrainConfig.from_dict(upgrade_train_config(saved)).to_dict()
    now = cfg.to_dict()
    if cfg.stage.init:  # a stage started from a checkpoint takes that checkpoint's model
        now["model"] = saved.get("model", {})
    elif not now["model"].get("scene_dim") and cfg.stage.scene_weight:  # sized from the data
        now["model"]["scene_dim"] = saved.get("model", {}).get("scene_dim", 0)
    diff = _first_difference(_comparable(now), _comparable(saved)) if saved else "train_config (missing)"
    if diff:
        raise ValueError(f"cannot resume {resume_from}: its config differs at {diff}; "
                         "use another run.out or run.resume=false")
    state = load_trainer_state(resume_from)
    if state["world_size"] != ranks.world:
        raise ValueError(f"cannot resume {resume_from}: it was written by {state['world_size']} data-parallel "
                         f"rank(s), this run has {ranks.world} (torchrun --nproc_per_node); use the same "
                         "number, another run.out or run.resume=false")
    return state


def _train(cfg: TrainConfig, ranks: Ranks, rank_device: torch.device | None, *, evaluate: Evaluate | None,
           given_model: dict | None, stop_after: int | None) -> dict:
    from .collectors.dataset import EpisodeDataset

    out = Path(cfg.run.out)
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.run.threads)
    try:
        dataset = EpisodeDataset(cfg.data.cache)
        resume_from = latest_checkpoint(out) if cfg.run.resume else None
        state = _resume_state(cfg, resume_from, ranks) if resume_from is not None else None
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
        sampler = StepSampler(dataset, batch_size=cfg.data.batch_size, every=cfg.memory.update_every,
                              capacity=stage.capacity, exclude_tasks=cfg.data.exclude_tasks, seed=cfg.run.seed,
                              pin_first=cfg.memory.pin_first, prioritized=cfg.data.prioritized)
        if ranks.distributed:
            sampler.shard(ranks.rank, ranks.world)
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
            rows = sampler.sample()
            last["index"] = rows.get("index")
            last.setdefault("first_rows", last["index"].tolist())
            batch = loss_batch(data, rows, lengths=dataset.lengths, vocabulary=stage.policy.vocabulary,
                               instructions=dataset.instructions, horizon=stage.policy.config.chunk_size,
                               max_words=stage.policy.config.max_words, memory=stage.memory,
                               token_cache=stage.token_cache, views=views, target=cfg.data.target)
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
                sampler.update_priority(last["index"], last["batch"].get(PER_SAMPLE_KEY).cpu())
            if average is not None:
                average.update_parameters(modules)

        checkpointer = Checkpointer(trainer, cfg, stage, sampler, log, average, ranks)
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
            (out / "result.json").write_text(json.dumps(result, indent=2))
        result["losses"] = log.losses
        return result
    finally:
        torch.set_num_threads(threads)


__all__ = ["train", "build_stage", "StepSampler", "OfflineSteps", "lr_factor", "latest_checkpoint",
           "completed_model", "load_trainer_state"]
