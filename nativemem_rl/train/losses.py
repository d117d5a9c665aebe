"""The three training stages as TorchRL ``LossModule``s; each is the base policy's native action loss.

=======================  ==================================  =====================================
loss                     memory input                        trainable (everything else frozen)
=======================  ==================================  =====================================
``ActionLoss``           none (single frame)                 VLA: vision encoder, backbone, head
``Stage1MemoryLoss``     history frames, tokenized inside    E_mem, q_mem (tokenizer), W_mem, b_mem
``Stage2FinetuneLoss``   cached q̂ (or frozen tokenizer)      backbone, head, W_mem, b_mem
                                                             (+ VLA vision encoder unless told not)
=======================  ==================================  =====================================

Freezing is stated twice on purpose: ``trainable_parameters()`` is what the
optimizer gets, and every other parameter the loss holds has
``requires_grad=False`` (so no gradient is even computed for it). Frozen
sub-modules stay in eval mode when the loss is put in train mode.

Every loss reads the current observation through the policy's keys and the
expert chunk ``("vla_action", "chunk")`` ``[B, H, A]`` with ``"action_is_pad"``
``[B, H]`` (True past the episode end), the TorchRL VLA schema's names.

With ``scene_weight > 0`` (stages 0 and 2, a policy with ``model.scene_dim``) the
loss also reads ``("label", "scene")`` ``[B, K]`` and adds ``loss_scene``: the
policy's scene read-out from the same patch tokens the action sees, so the vision
encoder learns where things are. The read-out head trains with the encoder.
With ``progress_weight > 0`` (stages 1 and 2, ``model.progress_classes``) it reads
``("label", "stage")`` ``[B]`` (the task stage reached before this step) and adds
``loss_progress``: a read-out of it from the backbone's outputs at the memory
tokens, so the memory learns to carry the task's progress. With ``recall_weight > 0``
(stage 2, ``model.recall_head``) it reads ``("recall", "column")`` ``[B]`` and the
scene labels and adds ``loss_recall``: a read-out, from the same memory tokens, of
the current xy of the object the memory must name (``train.recall``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY
from torchrl.objectives.common import LossModule

from ..model.memory_tokenizer import MemoryTokenizer
from ..model.policy import Memory, NativeMemPolicy
from .grounding import GROUNDING_COLUMN, GROUNDING_TOKENS
from .recall import RECALL_COLUMN


PER_SAMPLE_KEY = ("loss", "per_sample")  # written into the input batch: each sample's detached loss


class _NativeActionLoss(LossModule):
    @dataclass
    class _AcceptedKeys:
        """action_chunk: expert chunk [B, H, A]; action_is_pad: [B, H] bool, True = padding;
        scene_labels: [B, K] where things are (read with scene_weight > 0)."""

        action_chunk: NestedKey = ACTION_CHUNK_KEY
        action_is_pad: NestedKey = ACTION_IS_PAD_KEY
        scene_labels: NestedKey = ("label", "scene")
        progress_labels: NestedKey = ("label", "stage")
        grounding_tokens: NestedKey = GROUNDING_TOKENS
        grounding_column: NestedKey = GROUNDING_COLUMN
        recall_column: NestedKey = RECALL_COLUMN

    default_keys = _AcceptedKeys
    out_keys = ["loss_action"]

    def __init__(self, policy: NativeMemPolicy, *, reduction: str = "mean", scene_weight: float = 0.0,
                 progress_weight: float = 0.0, grounding_weight: float = 0.0, recall_weight: float = 0.0):
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if scene_weight < 0:
            raise ValueError(f"scene_weight must be >= 0, got {scene_weight}")
        if scene_weight and not policy.config.scene_dim:
            raise ValueError("scene_weight > 0 needs a policy with a scene read-out (model.scene_dim > 0; stage 2 "
                             "gets it from a stage 0 trained with stage.scene_weight > 0)")
        if progress_weight < 0:
            raise ValueError(f"progress_weight must be >= 0, got {progress_weight}")
        if progress_weight and not policy.config.progress_classes:
            raise ValueError("progress_weight > 0 needs a policy with a progress read-out (model.progress_classes "
                             "> 0; stage 1 adds it, stage 2 gets it from a stage 1 trained with "
                             "stage.progress_weight > 0)")
        if grounding_weight < 0:
            raise ValueError(f"grounding_weight must be >= 0, got {grounding_weight}")
        if grounding_weight and not policy.config.grounding_head:
            raise ValueError("grounding_weight > 0 needs a policy with a grounding read-out (model.grounding_head; "
                             "the stage builder adds it)")
        if recall_weight < 0:
            raise ValueError(f"recall_weight must be >= 0, got {recall_weight}")
        if recall_weight and not policy.config.recall_head:
            raise ValueError("recall_weight > 0 needs a policy with a recall read-out (model.recall_head; the stage "
                             "builder adds it)")
        super().__init__()
        self.policy = policy
        self.reduction = reduction
        self.scene_weight = scene_weight
        self.progress_weight = progress_weight
        self.grounding_weight = grounding_weight
        self.recall_weight = recall_weight

    def _read_out_trainable(self) -> list[tuple[str, nn.Parameter]]:
        g = self.policy.parameter_groups()
        return ((g["scene"] if self.scene_weight else []) + (g["progress"] if self.progress_weight else [])
                + (g["grounding"] if self.grounding_weight else []) + (g["recall"] if self.recall_weight else []))

    # -- which parameters this stage trains ----------------------------------------
    def _trainable(self) -> list[tuple[str, nn.Parameter]]:
        raise NotImplementedError

    def _frozen_modules(self) -> list[nn.Module]:
        raise NotImplementedError

    def _apply_freezing(self) -> None:
        trainable = {id(p) for _, p in self._trainable()}
        for param in self.parameters():
            param.requires_grad_(id(param) in trainable)
        self.train(self.training)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """What the optimizer of this stage gets."""
        return [p for _, p in self._trainable()]

    def named_trainable_parameters(self) -> list[tuple[str, nn.Parameter]]:
        return self._trainable()

    def train(self, mode: bool = True):
        super().train(mode)
        for module in self._frozen_modules():
            module.eval()
        return self

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    # -- shared pieces -----------------------------------------------------------------
    @property
    def in_keys(self):
        keys = self.tensor_keys
        p = self.policy.tensor_keys
        return [*self.policy.view_keys, p.state, p.instruction_tokens, keys.action_chunk, keys.action_is_pad,
                *([keys.scene_labels] if self.scene_weight or self.grounding_weight or self.recall_weight else []),
                *([keys.progress_labels] if self.progress_weight else []),
                *([keys.grounding_tokens, keys.grounding_column] if self.grounding_weight else []),
                *([keys.recall_column] if self.recall_weight else []),
                *self._memory_keys()]

    def _memory_keys(self) -> list[NestedKey]:
        return []

    def _target(self, td: TensorDictBase, batch: int):
        cfg = self.policy.config
        target = td.get(self.tensor_keys.action_chunk).reshape(batch, cfg.chunk_size, cfg.action_dim).float()
        is_pad = td.get(self.tensor_keys.action_is_pad, None)
        return target, None if is_pad is None else is_pad.reshape(batch, cfg.chunk_size).bool()

    def _native_objective(self, td: TensorDictBase, memory: Memory | None) -> TensorDict:
        images, state, words, _ = self.policy.read_observation(td)
        target, is_pad = self._target(td, images.shape[0])
        patches = self.policy.view_patches(images)
        context, valid = self.policy.encode(images, state, words, memory, patches)
        per_sample = self.policy.head.objective(context, valid, target, is_pad)
        td.set(PER_SAMPLE_KEY, per_sample.detach().reshape(td.batch_size))  # read by prioritized sampling
        out = {"loss_action": self._reduce(per_sample)}
        if self.scene_weight:
            labels = td.get(self.tensor_keys.scene_labels, None)
            if labels is None:
                raise KeyError(f"scene_weight > 0 but the batch has no {self.tensor_keys.scene_labels!r} (collect "
                               "the data again: episodes recorded before scene labels lack them)")
            scene = self.policy.scene_objective(patches, labels.reshape(images.shape[0], -1).float())
            out["loss_scene"] = self.scene_weight * self._reduce(scene)
        if self.progress_weight:
            stage = td.get(self.tensor_keys.progress_labels, None)
            if stage is None:
                raise KeyError(f"progress_weight > 0 but the batch has no {self.tensor_keys.progress_labels!r}")
            progress = self.policy.progress_objective(context, valid, memory, stage.reshape(-1))
            out["loss_progress"] = self.progress_weight * self._reduce(progress)
        if self.grounding_weight:
            out["loss_grounding"] = self.grounding_weight * self._reduce(
                self._grounding(td, images, state, patches))
        if self.recall_weight:
            column = td.get(self.tensor_keys.recall_column, None)
            if column is None:
                raise KeyError(f"recall_weight > 0 but the batch has no {self.tensor_keys.recall_column!r} "
                               "(train.recall.add_recall_columns gives each row its episode's column)")
            labels = td.get(self.tensor_keys.scene_labels).reshape(images.shape[0], -1).float()
            recall = self.policy.recall_objective(context, valid, memory, column.reshape(-1), labels)
            out["loss_recall"] = self.recall_weight * self._reduce(recall)
        return TensorDict(out, batch_size=[])

    def _grounding(self, td: TensorDictBase, images, state, patches) -> torch.Tensor:
        """Per-sample grounding loss [B]: 0 for rows given no phrase (their task names no objects)."""
        k = self.tensor_keys
        column = td.get(k.grounding_column, None)
        if column is None:
            raise KeyError(f"grounding_weight > 0 but the batch has no {k.grounding_column!r} "
                           "(train.grounding.add_grounding_queries gives each row its phrase)")
        column = column.reshape(-1)
        per_sample = state.new_zeros(images.shape[0])
        rows = (column >= 0).nonzero().flatten()
        if len(rows):
            labels = td.get(k.scene_labels).reshape(images.shape[0], -1).float()
            phrase = td.get(k.grounding_tokens).reshape(images.shape[0], -1)
            views = patches.unflatten(0, (images.shape[0], -1))[rows].flatten(0, 1)
            per_sample = per_sample.index_put((rows,), self.policy.grounding_objective(
                images[rows], state[rows], phrase[rows], column[rows], labels[rows], views))
        return per_sample

    def _reduce(self, per_sample: torch.Tensor) -> torch.Tensor:
        return {"mean": per_sample.mean, "sum": per_sample.sum, "none": lambda: per_sample}[self.reduction]()


class ActionLoss(_NativeActionLoss):
    """Stage 0: train the single-frame VLA (stand-in for a pretrained pi0.5); memory keys are ignored.

    Args:
        policy: the ``NativeMemPolicy``; its memory branch (W_mem, b_mem) is not trained here.
        train_vision: train the VLA's vision encoder too (default True).
    """

    def __init__(self, policy: NativeMemPolicy, *, train_vision: bool = True, reduction: str = "mean",
                 scene_weight: float = 0.0, grounding_weight: float = 0.0):
        super().__init__(policy, reduction=reduction, scene_weight=scene_weight, grounding_weight=grounding_weight)
        self.train_vision = train_vision
        self._apply_freezing()

    def _trainable(self):
        g = self.policy.parameter_groups()
        return (g["vision"] if self.train_vision else []) + g["backbone"] + g["head"] + self._read_out_trainable()

    def _frozen_modules(self):
        return [] if self.train_vision else [self.policy.vision]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        return self._native_objective(tensordict, memory=None)


class Stage1MemoryLoss(_NativeActionLoss):
    """Stage 1: VLA frozen; learn E_mem, q_mem, W_mem, b_mem through the VLA's own action loss.

    The history arrives as raw frames: the first frame of the episode, a recent
    window at the memory update rate and the current frame, each tokenized here
    (one q̂ per frame-view) so gradients reach the tokenizer.

    Keys: ``history_images`` [B, K, V, 3, H, W] uint8, ``history_mask`` [B, K]
    (False = empty slot, not tokenized), ``history_step`` [B, K] control steps.
    """

    @dataclass
    class _AcceptedKeys(_NativeActionLoss._AcceptedKeys):
        history_images: NestedKey = ("history", "images")
        history_mask: NestedKey = ("history", "mask")
        history_step: NestedKey = ("history", "step")

    default_keys = _AcceptedKeys

    def __init__(self, policy: NativeMemPolicy, tokenizer: MemoryTokenizer, *, reduction: str = "mean",
                 train_vla: bool = False, progress_weight: float = 0.0):
        super().__init__(policy, reduction=reduction, progress_weight=progress_weight)
        self.tokenizer = tokenizer
        self.train_vla = train_vla  # the "unfrozen VLA during stage 1" ablation
        self._apply_freezing()

    def _trainable(self):
        policy = (list(self.policy.named_parameters(prefix="policy")) if self.train_vla
                  else self.policy.parameter_groups()["memory"])
        return list(self.tokenizer.named_parameters(prefix="tokenizer")) + policy + (
            [] if self.train_vla else self._read_out_trainable())

    def _frozen_modules(self):
        return [] if self.train_vla else [self.policy]

    def _memory_keys(self):
        k = self.tensor_keys
        return [k.history_images, k.history_mask, k.history_step]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        memory = tokenize_history(self.tokenizer, tensordict.get(k.history_images), tensordict.get(k.history_mask),
                                  tensordict.get(k.history_step))
        return self._native_objective(tensordict, memory)


class Stage2FinetuneLoss(_NativeActionLoss):
    """Stage 2: tokenizer frozen; fine-tune the VLA backbone, action head, W_mem and b_mem with memory.

    Memory comes from cached q̂: ``memory_tokens`` [B, L, V, D], ``memory_mask``
    [B, L], ``memory_step`` [B, L] (the keys ``MemoryTokens`` writes online). If the
    tensordict has no cached tokens but history frames, and a tokenizer was
    given, the frozen tokenizer computes them here (same numbers, slower).

    Args:
        train_vision: also fine-tune the VLA's vision encoder (default True).
    """

    @dataclass
    class _AcceptedKeys(_NativeActionLoss._AcceptedKeys):
        memory_tokens: NestedKey = ("memory", "tokens")
        memory_mask: NestedKey = ("memory", "mask")
        memory_step: NestedKey = ("memory", "step")
        history_images: NestedKey = ("history", "images")
        history_mask: NestedKey = ("history", "mask")
        history_step: NestedKey = ("history", "step")

    default_keys = _AcceptedKeys

    def __init__(self, policy: NativeMemPolicy, tokenizer: MemoryTokenizer | None = None, *,
                 train_vision: bool = True, reduction: str = "mean", scene_weight: float = 0.0,
                 progress_weight: float = 0.0, grounding_weight: float = 0.0, recall_weight: float = 0.0):
        super().__init__(policy, reduction=reduction, scene_weight=scene_weight, progress_weight=progress_weight,
                         grounding_weight=grounding_weight, recall_weight=recall_weight)
        self.tokenizer = tokenizer
        self.train_vision = train_vision
        self._apply_freezing()

    def _trainable(self):
        g = self.policy.parameter_groups()
        return ((g["vision"] if self.train_vision else []) + g["backbone"] + g["head"] + g["memory"]
                + self._read_out_trainable())

    def _frozen_modules(self):
        frozen = [] if self.tokenizer is None else [self.tokenizer]
        return frozen + ([] if self.train_vision else [self.policy.vision])

    def _memory_keys(self):
        k = self.tensor_keys
        return [k.memory_tokens, k.memory_mask, k.memory_step]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        tokens = tensordict.get(k.memory_tokens, None)
        if tokens is not None:
            memory = Memory(tokens.float(), tensordict.get(k.memory_mask).bool(), tensordict.get(k.memory_step))
        elif self.tokenizer is not None and k.history_images in tensordict.keys(include_nested=True):
            with torch.no_grad():
                memory = tokenize_history(self.tokenizer, tensordict.get(k.history_images),
                                          tensordict.get(k.history_mask), tensordict.get(k.history_step))
        else:
            raise KeyError(f"Stage2FinetuneLoss needs cached memory at {k.memory_tokens!r} "
                           f"(or history frames at {k.history_images!r} and a tokenizer)")
        return self._native_objective(tensordict, memory)


def tokenize_history(tokenizer: MemoryTokenizer, images: torch.Tensor, mask: torch.Tensor,
                     step: torch.Tensor) -> Memory:
    """Frames [B, K, V, 3, H, W] -> Memory with q̂ [B, K, V, D]; empty slots are not tokenized (zeros)."""
    mask = mask.bool()
    b, k, v = images.shape[:3]
    q_hat = torch.zeros(b, k, v, tokenizer.token_dim, device=images.device)
    if mask.any():
        q_hat = q_hat.index_put((mask,), tokenizer(images[mask]))  # out of place: keeps the graph to E_mem
    return Memory(q_hat, mask, step)
