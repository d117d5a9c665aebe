"""``DenseHistoryPolicy``: the NativeMEM backbone fed *every* patch token of each history frame-view.

The baseline of the efficiency comparison (paper Fig. 5a) and the "dense short
history" ablation. Where NativeMEM compresses a frame-view into one token q̂
(M = 1 in the paper's |M_t| = V·T·N·M), this model keeps all P patch tokens of
the VLA's own vision encoder (M = P, 16 at 64x64 with 16x16 patches):

    x_t = [x_obs, x_prompt, b_mem, {obs_proj(P_τ^v) + view_embed[v] + sin(τ)}]

so a history frame-view enters the backbone exactly as the current one does
(same encoder, same ``obs_proj``, same view embedding), plus the control-step
encoding NativeMEM's memory tokens carry. It *is* a ``NativeMemPolicy``: the same
parameters (a NativeMEM checkpoint loads into it; ``w_mem`` is simply unused),
the same ``objective`` / ``sample_chunk`` / TensorDict call.

API
---
History keys (``read_memory`` reads them the way the policy reads
``("memory", ...)``; rename with ``set_keys``):

=======================  ===========================  ============================================
key                      shape                        meaning
=======================  ===========================  ============================================
("history", "patches")   float [B, L, V, P, Dv]       vision-encoder patch tokens of each frame-view
                                                      (preferred: compute once with ``history_patches``)
("history", "images")    uint8 [B, L, V, 3, H, W]     raw frames, encoded here when no patches are given
("history", "mask")      bool  [B, L]                 which slots hold a frame
("history", "step")      int   [B, L]                 control step at which each frame was seen
=======================  ===========================  ============================================

``read_memory(td)`` returns a ``policy.Memory`` whose ``tokens`` are those patches
(or images); pass it as the ``memory`` argument of ``objective`` and
``sample_chunk``. Images are encoded under the caller's grad mode, so gradients
reach the vision encoder when training on raw frames. ``DenseHistoryLoss`` is
the matching stage-2-style ``LossModule`` (backbone, head, ``b_mem``, optionally
the vision encoder).

Cost: 1 + L·V·P backbone tokens instead of 1 + L·V; attention is quadratic in that.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from ..model.policy import Memory, NativeMemPolicy
from ..model.transformer import sinusoidal
from ..train.losses import Stage2FinetuneLoss


class DenseHistoryPolicy(NativeMemPolicy):
    @dataclass
    class _AcceptedKeys(NativeMemPolicy._AcceptedKeys):
        history_patches: NestedKey = ("history", "patches")
        history_images: NestedKey = ("history", "images")
        history_mask: NestedKey = ("history", "mask")
        history_step: NestedKey = ("history", "step")

    def _update_keys(self) -> None:
        super()._update_keys()
        if not hasattr(self, "config"):
            return
        keys = self._tensor_keys
        self.in_keys = [*self.view_keys, keys.state, keys.instruction, keys.history_patches, keys.history_images,
                        keys.history_mask, keys.history_step]

    def history_patches(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 frames [B, L, V, 3, H, W] -> patch tokens [B, L, V, P, Dv] of the VLA's own vision encoder."""
        lead = images.shape[:3]
        patches = self.vision(images.reshape(-1, *images.shape[-3:]))
        return patches.reshape(*lead, *patches.shape[-2:])

    def read_memory(self, td: TensorDictBase) -> Memory | None:
        keys = self._tensor_keys
        history = td.get(keys.history_patches, None)
        if history is None:
            history = td.get(keys.history_images, None)
        if history is None:
            return None
        lead = 5 if history.dtype == torch.uint8 else 4  # dims after the slot axis: V,3,H,W or V,P,Dv
        slots = history.shape[-lead]
        return Memory(history.reshape(-1, *history.shape[-lead:]), td.get(keys.history_mask).reshape(-1, slots),
                      td.get(keys.history_step).reshape(-1, slots))

    def memory_tokens(self, memory: Memory):
        """History patches [B, L, V, P, Dv] (or frames) -> [b_mem, every patch token] [B, 1 + L*V*P, width], valid."""
        history, mask, step = memory
        used = mask.bool().any(0)
        if not bool(used.all()):  # slots empty in every sample: skip them, as NativeMemPolicy does
            history, mask, step = history[:, used], mask[:, used], step[:, used]
        if history.dtype == torch.uint8:
            history = self.history_patches(history)
        b, slots, views, patches = history.shape[:4]
        if views != len(self.config.views):
            raise ValueError(f"history has {views} views per slot, the policy has {len(self.config.views)}")
        when = sinusoidal(step, self.config.width, min_period=1.0, max_period=self.config.step_period)
        x = self.obs_proj(history) + self.view_embed[None, None, :, None] + when[:, :, None, None]
        valid = mask.bool().repeat_interleave(views * patches, 1)
        bos = self.b_mem.expand(b, 1, -1)
        return torch.cat([bos, x.flatten(1, 3)], 1), torch.cat([mask.bool().any(1, keepdim=True), valid], 1)


class DenseHistoryLoss(Stage2FinetuneLoss):
    """The native action loss of a ``DenseHistoryPolicy`` on its history keys.

    Trains the backbone, action head and ``b_mem`` (+ the vision encoder when
    ``train_vision``; history frames given as images are then encoded with
    gradients, otherwise without). No tokenizer: the history is dense.
    """

    def __init__(self, policy: DenseHistoryPolicy, *, train_vision: bool = True, reduction: str = "mean"):
        if not isinstance(policy, DenseHistoryPolicy):
            raise TypeError(f"DenseHistoryLoss needs a DenseHistoryPolicy, got {type(policy).__name__}")
        super().__init__(policy, None, train_vision=train_vision, reduction=reduction)

    def _trainable(self):
        g = self.policy.parameter_groups()
        b_mem = [(n, p) for n, p in g["memory"] if n == "b_mem"]  # w_mem is not used by the dense model
        return (g["vision"] if self.train_vision else []) + g["backbone"] + g["head"] + b_mem

    def _memory_keys(self):
        k = self.policy.tensor_keys
        return [k.history_patches, k.history_images, k.history_mask, k.history_step]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        memory = self.policy.read_memory(tensordict)
        if memory is not None and memory.tokens.dtype == torch.uint8 and not self.train_vision:
            with torch.no_grad():
                memory = Memory(self.policy.history_patches(memory.tokens), memory.mask, memory.step)
        return self._native_objective(tensordict, memory)


__all__ = ["DenseHistoryPolicy", "DenseHistoryLoss"]
