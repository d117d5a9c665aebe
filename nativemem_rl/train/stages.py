"""What each stage trains: the loss module, the policy and tokenizer it starts from (fresh, a stage
checkpoint, or a resumed step checkpoint), the memory mode of its batches, and the weight average."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from ..model.checkpoint import CheckpointError, load_checkpoint, weights_hash
from ..model.config import NativeMemConfig
from ..model.language import Vocabulary
from ..model.memory_tokenizer import MemoryTokenizer
from ..model.policy import NativeMemPolicy
from .config import TrainConfig
from .data_checks import scene_labels_of, scene_statistics
from .grounding import referent_table, task_referents
from .recall import recall_table
from .losses import ActionLoss, Stage1MemoryLoss, Stage2FinetuneLoss
from .token_cache import cache_path, read_token_cache


@dataclass
class StageModel:
    loss: torch.nn.Module
    policy: NativeMemPolicy
    tokenizer: MemoryTokenizer | None
    memory: str                     # loss_batch memory mode: none | frames | cached
    capacity: int                   # history slots sampled per row
    token_cache: torch.Tensor | None = None
    info: dict = field(default_factory=dict)
    referents: tuple[torch.Tensor, torch.Tensor] | None = None  # train.grounding.referent_table, with grounding
    recalls: torch.Tensor | None = None  # train.recall.recall_table, with recall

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
        added = policy.extend_vocabulary(dataset.instructions)
        if added:  # e.g. a base converted to a task whose instructions it has not read
            print(f"[train] stage.init {cfg.stage.init}: {len(added)} instruction words new to it, embedded as "
                  f"<unk> to start: {' '.join(added)}")
        if stage == 1:
            # the VLA of stage 0 is frozen; E_mem starts as its encoder, W_mem as its own projection
            tokenizer = MemoryTokenizer.from_policy(policy)
            policy.init_memory_projection()
            if cfg.stage.progress_weight and not policy.config.progress_classes:
                policy.add_progress_head(int(dataset.data.get(("next", "stage")).max()) + 1)
        elif stage == 2 and tokenizer is None:
            raise CheckpointError(f"stage.init {cfg.stage.init} holds no memory tokenizer; stage 2 starts from "
                                  "a stage 1 checkpoint")
    referents = grounding_referents(cfg, dataset, policy) if stage != 1 else None
    cfg.model = policy.config
    if labels is not None and labels.shape[-1] != policy.config.scene_dim:
        raise ValueError(f"stage.scene_weight={weight}: {dataset.path} has {labels.shape[-1]} scene labels per step "
                         f"but the policy reads out {policy.config.scene_dim} (model.scene_dim; stage 2 needs a "
                         "stage 0 trained with stage.scene_weight > 0 on data of the same tasks)")
    if stage == 0:
        loss = ActionLoss(policy, train_vision=cfg.stage.train_vision, scene_weight=weight,
                          grounding_weight=cfg.stage.grounding_weight)
        return StageModel(loss, policy, None, "none", 1, referents=referents)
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
    recalls = None
    if cfg.stage.recall_weight:
        recalls = recall_table(dataset)  # raises if no task of the data says what its memory must name
        if not policy.config.recall_head:
            policy.add_recall_head()
    loss = Stage2FinetuneLoss(policy, tokenizer, train_vision=cfg.stage.train_vision, scene_weight=weight,
                              progress_weight=cfg.stage.progress_weight, grounding_weight=cfg.stage.grounding_weight,
                              recall_weight=cfg.stage.recall_weight)
    return StageModel(loss, policy, tokenizer, "cached", cfg.memory.capacity, tokens,
                      {"token_cache": str(path), **info}, referents=referents, recalls=recalls)



def grounding_referents(cfg: TrainConfig, dataset, policy: NativeMemPolicy):
    """With ``stage.grounding_weight``: the data's phrase table (its words added to the vocabulary) and the
    policy's grounding read-out (added if it has none). None without."""
    if not cfg.stage.grounding_weight:
        return None
    policy.extend_vocabulary(sorted({p for t in {f["task"] for f in dataset.manifest["files"]}
                                     for p in task_referents(t)}))  # the phrases' words, before encoding them
    table = referent_table(dataset.manifest, policy.vocabulary, policy.config.max_words)  # raises if none
    if not policy.config.grounding_head:
        policy.add_grounding_head()
    return table


def evaluated_weights(stage: StageModel, average: AveragedModel | None):
    """(policy, tokenizer) that the stage's output stands for: the moving average if one is kept."""
    if average is None:
        return stage.policy, stage.tokenizer
    modules = average.module
    return modules["policy"], modules["tokenizer"] if "tokenizer" in modules else None


__all__ = ["StageModel", "build_stage", "weight_average", "evaluated_weights"]
