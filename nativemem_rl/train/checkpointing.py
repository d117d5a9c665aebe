"""The checkpoint format of a run: ``out/checkpoints/step_N`` (a model checkpoint plus
``trainer_state.pt``: the Trainer's state without the weights, and each rank's RNG and sampler state),
``out/model`` for the finished stage, and reading an older trainer state."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel
from torchrl.trainers import Trainer

from ..collectors.dataset import HistorySampler
from ..collectors.disk import atomic_folder
from ..model.checkpoint import (CheckpointError, checkpoint_bytes, read_meta, save_checkpoint, source_commit,
                                weights_hash)
from .config import TrainConfig
from .ddp import Ranks, gather
from .hooks import TrainLog
from .stages import StageModel, evaluated_weights

STATE_FILE = "trainer_state.pt"
STATE_VERSION = 2  # 1: the counters written by hand (read still, see load_trainer_state)
MODEL_DIR = "model"  # the finished stage: out/model (a plain model checkpoint)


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


class Checkpointer:
    """``post_steps`` hook: every ``checkpoint_every`` steps and at the last one, write a checkpoint.

    Every rank calls it (each rank's RNG and sampler state are gathered); rank 0 alone writes."""

    def __init__(self, trainer: Trainer, cfg: TrainConfig, stage: StageModel, sampler: HistorySampler,
                 log: TrainLog, average: AveragedModel | None = None, ranks: Ranks = Ranks(),
                 before: dict | None = None, dataset: dict | None = None, init_sha256: str | None = None):
        self.trainer, self.cfg, self.stage, self.average, self.ranks = trainer, cfg, stage, average, ranks
        self.dataset = dataset  # collectors.dataset.trained_on: the tasks, episodes and rows this stage trains on
        self.init_sha256 = init_sha256  # the start's (stage.init) weights as this stage loaded them
        self.sampler, self.log = sampler, log
        self.out = Path(cfg.run.out)
        self.saved: list[str] = []
        # the training time of this stage behind each checkpoint, summed over every resume (wall seconds, and
        # CPU seconds: each run's seconds times its threads and ranks; None after a resume from a checkpoint that
        # did not record them): the x of time-to-success curves
        before = {"train_seconds": 0.0, "train_cpu_seconds": 0.0} if before is None else before
        self.before, self.began = before, time.perf_counter()

    def __call__(self):
        step = self.trainer.collected_frames
        if step % self.cfg.run.checkpoint_every == 0 or step == self.cfg.optim.steps:
            self.save(step)

    def extra(self, step: int) -> dict:
        recent = [loss for _, loss in self.log.losses[-self.cfg.run.log_every:]]
        return {"train_config": self.cfg.to_dict(), "stage": self.cfg.stage.stage, "step": step,
                "commit": source_commit(),
                **({"init_sha256": self.init_sha256} if self.init_sha256 else {}),
                "total_steps": self.cfg.optim.steps, "complete": step >= self.cfg.optim.steps,
                **self.train_time(),
                "loss_recent": sum(recent) / len(recent) if recent else None,
                "tokenizer_hash": weights_hash(self.stage.tokenizer) if self.stage.tokenizer is not None else None,
                **({"token_cache": self.stage.info.get("token_cache")} if self.stage.memory == "cached" else {}),
                **({"dataset": self.dataset} if self.dataset else {})}

    def train_time(self) -> dict:
        elapsed, cpus = time.perf_counter() - self.began, self.cfg.run.threads * self.ranks.world
        wall, cpu = self.before.get("train_seconds"), self.before.get("train_cpu_seconds")
        return {"train_seconds": None if wall is None else round(wall + elapsed, 3),
                "train_cpu_seconds": None if cpu is None else round(cpu + elapsed * cpus, 3)}

    def save(self, step: int) -> Path:
        """Write ``checkpoints/step_N`` whole or not at all: it is filled under a temporary name and renamed,
        its size checked first; older checkpoints are removed (and ``out/model`` replaced) only after it is
        complete, so a save that fails half-way (a full disk) leaves the previous checkpoint as it was."""
        folder = checkpoint_dir(self.out, step)
        ranks = gather({"torch_rng": torch.get_rng_state(), "sampler": self.sampler.state_dict()})
        if not self.ranks.main:
            return folder
        for stale in (self.out / "checkpoints").glob(".step_*.tmp"):  # left by a killed save
            shutil.rmtree(stale, ignore_errors=True)
        weights = {"weights": "raw"} if self.average is not None else {}
        trainer = self.trainer.state_dict()
        trainer.pop("loss_module")  # the weights are model.safetensors
        state = {"version": STATE_VERSION, "step": step, "world_size": self.ranks.world, "trainer": trainer,
                 "ranks": ranks}
        need = checkpoint_bytes(self.stage.policy, self.stage.tokenizer) + tensor_bytes(state) + 1_000_000
        with atomic_folder(folder, need=need, what=f"checkpoint of step {step}") as tmp:
            save_checkpoint(tmp, self.stage.policy, self.stage.tokenizer, extra={**self.extra(step), **weights})
            with open(tmp / STATE_FILE, "wb") as f:  # a file object: a full disk is then an OSError under torch's
                torch.save(state, f)                   # RuntimeError (with a path it is a bare iostream error)
        self.saved.append(str(folder))
        for old in sorted((self.out / "checkpoints").glob("step_*"))[:-self.cfg.run.keep_checkpoints]:
            shutil.rmtree(old, ignore_errors=True)
        if step >= self.cfg.optim.steps:
            policy, tokenizer = evaluated_weights(self.stage, self.average)
            weights = {"weights": "ema", "ema_decay": self.cfg.optim.ema_decay} if self.average is not None else {}
            with atomic_folder(self.out / MODEL_DIR, need=checkpoint_bytes(policy, tokenizer),
                               what="the finished model") as tmp:  # the previous out/model stays until then
                save_checkpoint(tmp, policy, tokenizer, extra={**self.extra(step), **weights})
        return folder


def tensor_bytes(obj) -> int:
    """The bytes of every tensor in a nested state (dicts, lists, tuples): about what ``torch.save`` writes."""
    if isinstance(obj, torch.Tensor):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(tensor_bytes(v) for v in obj)
    return 0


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


__all__ = ["STATE_FILE", "STATE_VERSION", "MODEL_DIR", "Checkpointer", "checkpoint_dir", "latest_checkpoint",
           "completed_model", "load_trainer_state"]
