"""``NativeMemPolicy``: a single-frame VLA that also reads native memory tokens (paper section 3.2).

The backbone is a transformer over

    x_t = [x_obs, x_prompt(ℓ, s_t), M_t]                              (eq. 7)

- x_obs: the ViT patch tokens of every current view, projected to the VLA
  width, plus a learned view embedding (with ``layout_token``, one more token
  per view: every patch token cut to 16 features and flattened through one
  linear layer, so where things lie reaches the backbone without attention
  having to find the patch first);
- x_prompt: one token per instruction word (word + position embedding), one
  token for the proprioceptive state and, with ``scene_token``, one for the
  scene read-out's estimate of where things are (computed from x_obs's patches);
- M_t = [b_mem, {m_τ^v}] with m_τ^v = W_mem q̂_τ^v (eqs. 5, 6), plus the same view
  embedding as x_obs and a sinusoidal encoding of the control step τ at which
  the frame was seen. Memory slots are unordered (``MemoryTokens`` keeps a ring
  buffer): order comes from τ only. Empty slots are key-padded away, and
  b_mem is padded away too when a sample has no memory at all.

An action head (flow matching or L1, see ``action_heads``) cross-attends to the
backbone output. With no memory in the batch the memory branch is skipped, so
the policy is exactly the single-frame VLA; within a mixed batch a sample
without memory sees only zero-weight memory keys.

It is a ``torchrl.modules.vla.VLAWrapperBase``: canonical keys in,
``("vla_action", "chunk")`` out. Keys it reads besides the wrapper's own:
``("language", "tokens")`` (word ids, used instead of the instruction string
when present) and ``("memory", "tokens" | "mask" | "step")`` (optional).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType
from tensordict.nn.probabilistic import interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules.vla import VLAWrapperBase

from .action_heads import make_action_head
from .config import NativeMemConfig
from .language import UNK, Vocabulary
from .transformer import Block, key_padding, reuse_context_kv, sinusoidal
from .vision import VisionEncoder


LAYOUT_FEATURES = 16
SCENE_HIDDEN = 256


class Memory(NamedTuple):
    tokens: torch.Tensor  # [B, L, V, D] q̂ of each stored frame-view
    mask: torch.Tensor    # [B, L] which slots hold a frame
    step: torch.Tensor    # [B, L] control step at which each slot's frame was seen


class NativeMemPolicy(VLAWrapperBase):
    @dataclass
    class _AcceptedKeys(VLAWrapperBase._AcceptedKeys):
        instruction_tokens: NestedKey = ("language", "tokens")
        memory_tokens: NestedKey = ("memory", "tokens")
        memory_mask: NestedKey = ("memory", "mask")
        memory_step: NestedKey = ("memory", "step")

    def __init__(self, config: NativeMemConfig, vocabulary: Vocabulary, **wrapper_kwargs):
        super().__init__(action_dim=config.action_dim, chunk_size=config.chunk_size, action_head="continuous",
                         use_state=True, **wrapper_kwargs)
        cfg = self.config = config
        self.vocabulary = vocabulary
        views, width = len(cfg.views), cfg.width
        # x_obs: the vision encoder the memory tokenizer is copied from
        self.vision = VisionEncoder(image_size=cfg.image_size, patch_size=cfg.patch_size, stem=cfg.stem,
                                    width=cfg.vision_width, depth=cfg.vision_depth, heads=cfg.vision_heads,
                                    mlp_ratio=cfg.mlp_ratio)
        self.obs_proj = nn.Linear(cfg.vision_width, width)
        if cfg.layout_token:
            self.layout = nn.Sequential(nn.Linear(cfg.vision_width, LAYOUT_FEATURES), nn.Flatten(-2),
                                        nn.Linear(LAYOUT_FEATURES * cfg.tokens_per_view, width))
        self.view_embed = nn.Parameter(torch.randn(views, width) * 0.02)
        # x_prompt(ℓ, s)
        self.word_embed = nn.Embedding(len(vocabulary), width, padding_idx=0)
        self.word_position = nn.Parameter(torch.randn(cfg.max_words, width) * 0.02)
        self.state_in = nn.Linear(cfg.state_dim, width)
        # the memory branch of the policy: W_mem (eq. 5) and b_mem (eq. 6)
        self.w_mem = nn.Linear(cfg.vision_width, width)
        self.b_mem = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        # backbone and action head
        self.blocks = nn.ModuleList(Block(width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(width)
        self.head = make_action_head(cfg)
        if cfg.scene_dim:  # read-out of where things are, from every view's patch tokens (training signal only)
            self.scene_head = nn.Sequential(nn.Linear(views * cfg.tokens_per_view * cfg.vision_width, SCENE_HIDDEN),
                                            nn.GELU(), nn.Linear(SCENE_HIDDEN, cfg.scene_dim))
            self.register_buffer("scene_mean", torch.zeros(cfg.scene_dim))
            self.register_buffer("scene_std", torch.ones(cfg.scene_dim))
        if cfg.scene_token:
            if not cfg.scene_dim:
                raise ValueError("model.scene_token needs a scene read-out (model.scene_dim > 0: train stage 0 "
                                 "with stage.scene_weight > 0 on data with scene labels)")
            self.scene_in = nn.Linear(cfg.scene_dim, width)
        if cfg.progress_classes:
            self.add_progress_head(cfg.progress_classes)
        if cfg.grounding_head:
            self.add_grounding_head()
        if cfg.recall_head:
            self.add_recall_head()
        self._update_keys()

    # -- parameters by role (the losses freeze by these groups) ----------------------
    def parameter_groups(self) -> dict[str, list[tuple[str, nn.Parameter]]]:
        """``vision`` (VLA encoder), ``memory`` (W_mem, b_mem), ``head``, ``scene``, ``progress`` and
        ``grounding``, ``recall`` (the read-outs, if any), ``backbone`` (everything else)."""
        groups = {"vision": [], "memory": [], "head": [], "scene": [], "progress": [], "grounding": [],
                  "recall": [], "backbone": []}
        for name, param in self.named_parameters():
            root = name.split(".")[0]
            group = {"vision": "vision", "w_mem": "memory", "b_mem": "memory", "head": "head",
                     "scene_head": "scene", "progress_head": "progress",
                     "grounding_head": "grounding", "recall_head": "recall"}.get(root, "backbone")
            groups[group].append((name, param))
        return groups

    def init_memory_projection(self) -> None:
        """Start W_mem as the VLA's own observation projection, so q̂ ≈ a patch token lands in native token space."""
        with torch.no_grad():
            self.w_mem.weight.copy_(self.obs_proj.weight)
            self.w_mem.bias.copy_(self.obs_proj.bias)

    def extend_vocabulary(self, instructions) -> list[str]:
        """Add the words of ``instructions`` this policy does not know; -> the words added, in order.

        A checkpoint continued on new instructions (a base converted to a task it was not trained on) would
        otherwise read every new word as ``<unk>``. Each new word's embedding starts as the ``<unk>`` row, so
        the policy acts exactly as before until training separates them."""
        known = set(self.vocabulary.tokens)
        new = [w for w in Vocabulary.from_instructions(instructions).tokens if w not in known]
        if not new:
            return []
        old = self.word_embed
        self.vocabulary = Vocabulary([*self.vocabulary.tokens, *new])
        self.word_embed = nn.Embedding(len(self.vocabulary), old.embedding_dim, padding_idx=0)
        with torch.no_grad():
            self.word_embed.weight[:len(old.weight)] = old.weight
            self.word_embed.weight[len(old.weight):] = old.weight[self.vocabulary.index[UNK]]
        return new

    # -- keys ------------------------------------------------------------------------
    @property
    def view_keys(self) -> list[NestedKey]:
        keys = self._tensor_keys
        return [keys.image if v == "image" else keys.wrist_image for v in self.config.views]

    def _update_keys(self) -> None:
        super()._update_keys()
        if not hasattr(self, "config"):  # VLAWrapperBase.__init__ calls this before the config is set
            return
        keys = self._tensor_keys
        self.in_keys = [*self.view_keys, keys.state, keys.instruction, keys.memory_tokens, keys.memory_mask,
                        keys.memory_step]

    # -- reading a TensorDict ----------------------------------------------------------
    def tokenize(self, instructions: list[str]) -> torch.Tensor:
        return self.vocabulary.encode_batch(instructions, self.config.max_words)

    def _instruction_words(self, td: TensorDictBase, batch: int) -> torch.Tensor:
        words = td.get(self._tensor_keys.instruction_tokens, None)
        if words is not None:
            return words.reshape(batch, -1)
        text = td.get(self._tensor_keys.instruction)
        text = text.tolist() if hasattr(text, "tolist") else text
        if isinstance(text, str):
            text = [text] * batch

        def flat(x):
            return [s for item in x for s in flat(item)] if isinstance(x, (list, tuple)) else [str(x)]

        text = flat(text)
        if len(text) == 1 and batch != 1:
            text = text * batch
        return self.tokenize(text)

    def read_observation(self, td: TensorDictBase):
        """(images [N, V, 3, H, W], state [N, S], words [N, max_words], batch shape) with batch dims flattened."""
        images = torch.stack([td.get(k) for k in self.view_keys], -4)
        batch = images.shape[:-4]
        images = images.reshape(-1, *images.shape[-4:])
        state = td.get(self._tensor_keys.state).reshape(images.shape[0], -1).float()
        words = self._instruction_words(td, images.shape[0]).to(images.device)
        return images, state, words, batch

    def read_memory(self, td: TensorDictBase) -> Memory | None:
        keys = self._tensor_keys
        tokens = td.get(keys.memory_tokens, None)
        if tokens is None:
            return None
        mask, step = td.get(keys.memory_mask), td.get(keys.memory_step)
        slots = tokens.shape[-3]
        return Memory(tokens.reshape(-1, *tokens.shape[-3:]), mask.reshape(-1, slots), step.reshape(-1, slots))

    # -- the model ----------------------------------------------------------------------
    def view_patches(self, images: torch.Tensor) -> torch.Tensor:
        """[B, V, 3, H, W] -> the vision encoder's patch tokens [B*V, P, Dv]."""
        return self.vision(images.flatten(0, 1))

    def observation_tokens(self, images: torch.Tensor, patches: torch.Tensor | None = None) -> torch.Tensor:
        """x_obs: [B, V, 3, H, W] -> [B, V * P, width] ([B, V * (P + 1), width] with the layout token).
        ``patches``: ``view_patches(images)`` when the caller has them already."""
        b, v = images.shape[:2]
        patches = self.view_patches(images) if patches is None else patches  # [B*V, P, Dv]
        x = self.obs_proj(patches)
        if self.config.layout_token:
            x = torch.cat([x, self.layout(patches)[:, None]], 1)
        x = x.unflatten(0, (b, v)) + self.view_embed[None, :, None]
        return x.flatten(1, 2)

    def prompt_tokens(self, words: torch.Tensor, state: torch.Tensor, patches: torch.Tensor | None = None):
        """x_prompt(ℓ, s): words [B, Nw] (0 = pad) and state [B, S] -> tokens [B, Nw + 1, width], valid.
        With ``scene_token``, ``patches`` (``view_patches`` output) adds the scene token: [B, Nw + 2, width]."""
        n = words.shape[1]
        extra = [self.state_in(state)[:, None]]
        if self.config.scene_token:
            extra.append(self.scene_in(self.scene_head(patches.reshape(words.shape[0], -1)).detach())[:, None])
        x = torch.cat([self.word_embed(words) + self.word_position[:n], *extra], 1)
        valid = torch.cat([words != 0, words.new_ones(words.shape[0], len(extra), dtype=torch.bool)], 1)
        return x, valid

    def memory_tokens(self, memory: Memory):
        """M_t: q̂ [B, L, V, D] -> [b_mem, {m_τ^v}] tokens [B, 1 + L*V, width], valid."""
        q_hat, mask, step = memory
        used = mask.bool().any(0)
        if not bool(used.all()):  # a preallocated queue not yet full: cost follows the frames held, not capacity
            q_hat, mask, step = q_hat[:, used], mask[:, used], step[:, used]
        b, slots, views = q_hat.shape[:3]
        if views != len(self.config.views):
            raise ValueError(f"memory has {views} views per slot, the policy has {len(self.config.views)}")
        m = self.w_mem(q_hat)                                                      # m_τ^v = W_mem q̂_τ^v (eq. 5)
        when = sinusoidal(step, self.config.width, min_period=1.0, max_period=self.config.step_period)
        m = (m + self.view_embed[None, None] + when[:, :, None]).flatten(1, 2)
        valid = mask.bool().repeat_interleave(views, 1)
        bos = self.b_mem.expand(b, 1, -1)
        tokens = torch.cat([bos, m], 1)                                            # [b_mem, {m_τ^v}] (eq. 6)
        return tokens, torch.cat([mask.bool().any(1, keepdim=True), valid], 1)

    def encode(self, images, state, words, memory: Memory | None = None, patches: torch.Tensor | None = None):
        """Backbone tokens over x_t = [x_obs, x_prompt, M_t] (eq. 7) -> (context [B, S, width], valid [B, S])."""
        patches = self.view_patches(images) if patches is None else patches
        obs = self.observation_tokens(images, patches)
        prompt, prompt_valid = self.prompt_tokens(words, state, patches)
        parts = [obs, prompt]
        valid = [torch.ones(obs.shape[:2], dtype=torch.bool, device=obs.device), prompt_valid]
        if memory is not None and bool(memory.mask.any()):
            mem, mem_valid = self.memory_tokens(memory)
            parts.append(mem)
            valid.append(mem_valid)
        x, valid = torch.cat(parts, 1), torch.cat(valid, 1)
        mask = key_padding(valid)
        for block in self.blocks:
            x = block(x, mask=mask)
        return self.norm(x), valid

    def objective(self, images, state, words, target, is_pad=None, memory: Memory | None = None) -> torch.Tensor:
        """The base policy's native action loss, per sample [B]."""
        context, valid = self.encode(images, state, words, memory)
        return self.head.objective(context, valid, target, is_pad)

    # -- scene read-out (model.scene_dim > 0) --------------------------------------------
    def set_scene_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Label mean and std [scene_dim] of the training data: the head predicts standardised labels."""
        with torch.no_grad():
            self.scene_mean.copy_(mean)
            self.scene_std.copy_(std.clamp_min(1e-6))

    def predict_scene(self, patches: torch.Tensor, batch: int) -> torch.Tensor:
        """``view_patches`` output [B*V, P, Dv] -> scene labels [B, scene_dim] in the labels' own units."""
        return self.scene_head(patches.reshape(batch, -1)) * self.scene_std + self.scene_mean

    # -- progress read-out (model.progress_classes > 0) -----------------------------------
    def add_progress_head(self, classes: int) -> None:
        """A linear read-out of the task stage from the backbone's memory tokens (stage 1 adds it)."""
        self.config.progress_classes = classes
        self.progress_head = nn.Linear(self.config.width, classes)

    def progress_objective(self, context: torch.Tensor, valid: torch.Tensor, memory: Memory | None,
                           stage: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of the stage reached so far [B] from the mean of the backbone's outputs at the memory
        tokens, per sample [B] (0 for a sample without memory: nothing to read it from)."""
        if memory is None or not bool(memory.mask.any()):
            return context.new_zeros(context.shape[0])
        loss = nn.functional.cross_entropy(self.progress_head(self._memory_outputs(context, valid, memory)),
                                           stage.long(), reduction="none")
        return loss * memory.mask.any(1).float()

    def _memory_outputs(self, context: torch.Tensor, valid: torch.Tensor, memory: Memory) -> torch.Tensor:
        """The mean of the backbone's outputs at the memory tokens [b_mem, m] (the last of ``encode``'s), [B, width]."""
        start = context.shape[1] - (1 + int(memory.mask.bool().any(0).sum()) * len(self.config.views))
        mem_valid = valid[:, start:].float()
        return (context[:, start:] * mem_valid[..., None]).sum(1) / mem_valid.sum(1, keepdim=True).clamp_min(1)

    # -- recall read-out (model.recall_head) ----------------------------------------------
    def add_recall_head(self) -> None:
        """A linear read-out, from the backbone's memory tokens, of the current xy of what the memory must name."""
        self._add_xy_head("recall")

    def recall_objective(self, context: torch.Tensor, valid: torch.Tensor, memory: Memory | None,
                         column: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Squared error of the standardised xy (scene-label columns ``column``, ``column + 1`` of ``labels``
        [B, K]) of the object the memory must name, read from the mean of the backbone's outputs at the memory
        tokens, per sample [B]; 0 where a row has no memory or no such object (column -1)."""
        out = context.new_zeros(context.shape[0])
        if memory is None or not bool(memory.mask.any()):
            return out
        rows = ((column >= 0) & memory.mask.bool().any(1)).nonzero().flatten()
        if not len(rows):
            return out
        pooled = self._memory_outputs(context, valid, memory)[rows]
        target = self._standardised_xy(labels[rows], column[rows])
        return out.index_put((rows,), ((self.recall_head(pooled) - target) ** 2).mean(-1))

    # -- the xy read-outs (grounding, recall) ------------------------------------------
    def _add_xy_head(self, name: str) -> None:
        """``<name>_head``: a linear read-out of an object's standardised xy (in the scene labels' units)."""
        if not self.config.scene_dim:
            raise ValueError(f"a {name} read-out needs the scene labels' statistics (model.scene_dim > 0: a "
                             "stage 0 trained with stage.scene_weight > 0)")
        setattr(self.config, f"{name}_head", True)
        setattr(self, f"{name}_head", nn.Linear(self.config.width, 2))

    def _standardised_xy(self, labels: torch.Tensor, column: torch.Tensor) -> torch.Tensor:
        """Scene-label columns ``column``, ``column + 1`` of ``labels`` [B, K], standardised: [B, 2]."""
        columns = torch.stack([column, column + 1], 1)
        return (labels.gather(1, columns) - self.scene_mean[columns]) / self.scene_std[columns]

    # -- grounding read-out (model.grounding_head) ----------------------------------------
    def add_grounding_head(self) -> None:
        """A linear read-out of an object's xy from the backbone's outputs at the words naming it."""
        self._add_xy_head("grounding")

    def grounding_objective(self, images: torch.Tensor, state: torch.Tensor, phrase: torch.Tensor,
                            column: torch.Tensor, labels: torch.Tensor, patches: torch.Tensor) -> torch.Tensor:
        """Squared error of the standardised xy of the object ``phrase`` [B, Nw] names (scene-label columns
        ``column``, ``column + 1`` of ``labels`` [B, K]), read from the mean of the backbone's outputs at the
        phrase's words; the policy sees its views and state, the phrase instead of its instruction, no memory.
        Per sample [B]."""
        context, valid = self.encode(images, state, phrase, None, patches)
        words = phrase.shape[1]
        start = context.shape[1] - (words + 1 + int(self.config.scene_token))  # x_prompt = [words, state, scene]
        at_words = valid[:, start:start + words].float()
        pooled = ((context[:, start:start + words] * at_words[..., None]).sum(1)
                  / at_words.sum(1, keepdim=True).clamp_min(1))
        return ((self.grounding_head(pooled) - self._standardised_xy(labels, column)) ** 2).mean(-1)

    def scene_objective(self, patches: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """Mean squared error of the standardised read-out, per sample [B]; NaN labels (padding) are skipped."""
        pred = self.scene_head(patches.reshape(labels.shape[0], -1))
        known = ~labels.isnan()
        error = ((pred - (labels.nan_to_num() - self.scene_mean) / self.scene_std) ** 2) * known
        return error.sum(-1) / known.sum(-1).clamp_min(1)

    def sample_chunk(self, images, state, words, memory: Memory | None = None, *, random: bool = False):
        context, valid = self.encode(images, state, words, memory)
        with reuse_context_kv(self.head):  # every Euler step attends to the same backbone tokens
            return self.head.sample(context, valid, random=random)

    # -- VLAWrapperBase hook ---------------------------------------------------------------
    def _predict_chunk(self, tensordict: TensorDictBase) -> torch.Tensor:
        images, state, words, batch = self.read_observation(tensordict)
        mode = interaction_type() or self.default_interaction_type
        chunk = self.sample_chunk(images, state, words, self.read_memory(tensordict),
                                  random=mode == InteractionType.RANDOM)
        return chunk.reshape(*batch, *chunk.shape[-2:])

