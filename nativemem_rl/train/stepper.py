"""The optimizer step of ``training``: TorchRL's ``DefaultOptimizationStepper`` with a non-finite guard.

A NaN or inf in a loss term or in the gradient norm stops the step before ``optimizer.step()``: the
gradients are dropped, so neither the parameters nor the optimizer's moments change, and ``skipped``
tells the ``post_optim`` hooks (schedule, weight average, priorities) to leave theirs alone too. After
``max_nonfinite`` such steps of a run the stepper raises ``NonFiniteTrainingError`` naming the step, the
non-finite terms and the dataset rows of the batch; the checkpoints written before are untouched.

Under ``torch.distributed`` one ``all_reduce`` per step averages the logged loss terms over the ranks
and agrees on the skip (a NaN on one rank skips the step on every rank, so the weights stay equal).
"""

from __future__ import annotations

from typing import Callable

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torchrl.trainers.trainers import DefaultOptimizationStepper


class NonFiniteTrainingError(RuntimeError):
    """Too many optimizer steps had a NaN/inf loss or gradient."""


class GuardedStepper(DefaultOptimizationStepper):
    """``DefaultOptimizationStepper`` that skips non-finite steps and stops after ``max_nonfinite`` of them.

    ``rows()`` gives the storage indices of the batch being stepped (for the error message)."""

    def __init__(self, max_nonfinite: int, rows: Callable[[], torch.Tensor | None] = lambda: None):
        super().__init__()
        self.max_nonfinite, self.rows = max_nonfinite, rows
        self.skipped = False            # the last step was dropped (read by the post_optim hooks)
        self.nonfinite_steps: list[int] = []

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses = trainer.compute_loss(sub_batch)
        terms = [key for key in losses.keys() if key.startswith("loss")]
        sum(losses.get(key) for key in terms).backward()  # under DDP this averages the gradients
        params = [p for group in trainer.optimizer.param_groups for p in group["params"]]
        norm = torch.nn.utils.clip_grad_norm_(params, trainer.clip_norm if trainer.clip_norm else float("inf"))
        values = torch.stack([losses.get(key).detach().float().reshape(()) for key in terms] +
                             [norm.detach().float().reshape(())]).cpu()
        bad = [name for name, v in zip([*terms, "grad_norm"], values) if not torch.isfinite(v)]
        values = self._mean_over_ranks(values, bool(bad))
        nonfinite = bool(values[-1])  # any rank
        values = values[:-1]
        out = losses.detach()
        for key, value in zip(terms, values[:len(terms)]):
            out.set(key, value)
        out.set("grad_norm", values[len(terms)])
        self.skipped = nonfinite
        if nonfinite:
            trainer.optimizer.zero_grad(set_to_none=True)  # nothing of this step reaches the weights
            self._refuse(trainer.collected_frames, bad)
        else:
            trainer.optimizer.step()
            trainer.optimizer.zero_grad()
        return out

    @staticmethod
    def _mean_over_ranks(values: torch.Tensor, bad: bool) -> torch.Tensor:
        """[terms..., grad_norm] -> their mean over ranks, followed by 1.0 if any rank was non-finite."""
        flagged = torch.cat([values, torch.tensor([float(bad)])])
        if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
            return flagged
        world = dist.get_world_size()
        device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"
        flagged = torch.nan_to_num(flagged, nan=float("inf")).to(device)  # inf survives a sum, NaN too, but
        dist.all_reduce(flagged)                                          # keep it one kind in the message
        flagged = flagged.cpu()
        return torch.cat([flagged[:-1] / world, (flagged[-1:] > 0).float()])

    def _refuse(self, step: int, bad: list[str]) -> None:
        self.nonfinite_steps.append(step)
        rows = self.rows()
        where = [(bad, rows.tolist() if rows is not None else None)]
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            gathered = [None] * dist.get_world_size()
            dist.all_gather_object(gathered, where[0])  # every rank's terms and rows
            where = gathered
        if len(self.nonfinite_steps) < self.max_nonfinite:
            return
        parts = []
        for rank, (terms, index) in enumerate(where):
            if len(where) > 1 and not terms:
                continue
            who = f"rank {rank}: " if len(where) > 1 else ""
            parts.append(f"{who}non-finite {', '.join(terms) or 'grad_norm (from another rank)'} "
                         f"with dataset rows {index}")
        raise NonFiniteTrainingError(
            f"step {step}: {'; '.join(parts)}; that is {len(self.nonfinite_steps)} non-finite steps "
            f"(at {self.nonfinite_steps}), optim.max_nonfinite_steps={self.max_nonfinite}: stopping. None of "
            "them changed the weights; the last checkpoint before is intact (check those rows, lower optim.lr, "
            "or raise optim.max_nonfinite_steps)")
