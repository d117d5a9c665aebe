"""The Trainer hooks around the optimizer step: the learning-rate schedule (``lr_factor``), the loggers
(TorchRL's CSV and TensorBoard loggers), the per-step loss log (``TrainLog``) and the periodic evaluation."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import torch
from tensordict import TensorDictBase
from torch.optim.swa_utils import AveragedModel
from torchrl.trainers import Trainer

from ..model.memory_tokenizer import MemoryTokenizer
from ..model.policy import NativeMemPolicy
from .stages import StageModel, evaluated_weights
from ..collectors.disk import write_text

Evaluate = Callable[[NativeMemPolicy, "MemoryTokenizer | None", int], dict]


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
            write_text(path, "".join(r + "\n" for r in rows))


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
        for key in ("loss_scene", "loss_progress", "loss_grounding", "loss_recall"):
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


__all__ = ["lr_factor", "Loggers", "TrainLog", "PeriodicEvaluation", "Evaluate"]
