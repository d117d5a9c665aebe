"""Model hyper-parameters: one dataclass, every field with its default and meaning.

``NativeMemConfig.from_dict`` is how YAML reaches the model: an unknown key or a
value of the wrong type is an error that names the key. The model reads nothing
but this object.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..collectors.fields import from_dict

VIEWS = ("image", "wrist_image")  # the camera keys ("observation", name) a VLA wrapper knows
ACTION_HEADS = ("flow", "l1")
STEMS = ("patch", "conv")


@dataclass
class NativeMemConfig:
    # -- inputs ---------------------------------------------------------------
    image_size: int = 64                 # square camera images, side in pixels
    views: tuple[str, ...] = VIEWS       # cameras ("observation", name), in token order; V = len(views)
    state_dim: int = 16                  # proprioceptive state size
    action_dim: int = 4                  # one action (dx, dy, dz, gripper)
    chunk_size: int = 8                  # H: actions predicted per chunk
    max_words: int = 24                  # instruction words kept (longer ones are cut; PutBackBlock has 20)
    # -- vision encoder (ViT, one view at a time; its width is the memory-token dim D) --
    patch_size: int = 16                 # patch side; (image_size / patch_size)^2 tokens per view
    stem: str = "patch"                  # "patch": one linear patch embedding (ViT); "conv": stride-2 3x3
                                         # convolutions down to the same patch grid (ViT with early convolutions)
    vision_width: int = 128
    layout_token: bool = False           # one more token per view: all patch tokens, each cut to 16 features,
                                         # flattened through one linear layer (where things are, at once)
    vision_depth: int = 4
    vision_heads: int = 4
    # -- VLA backbone over [obs, prompt, memory] ------------------------------
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0               # MLP hidden = mlp_ratio * width (all transformers)
    step_period: float = 10000.0         # longest period of the memory step's sinusoidal encoding
    # -- action head: a chunk decoder cross-attending to the backbone tokens ---
    action_head: str = "flow"            # "flow": flow matching as pi0.5; "l1": L1 chunk regression
    head_depth: int = 2
    flow_steps: int = 10                 # Euler steps when sampling a chunk (flow head)
    flow_time_alpha: float = 1.5         # flow time t ~ Beta(alpha, beta), pi0's choice emphasises noisy t
    flow_time_beta: float = 1.0
    # -- scene read-out (a training signal; with scene_token the action reads its estimate too) ---
    scene_dim: int = 0                   # > 0: an MLP from the current views' patch tokens predicts this many
                                         # standardised scene labels ("label", "scene"), trained with
                                         # stage.scene_weight; 0 = no read-out head
    scene_token: bool = False            # the read-out's estimate (detached: only the scene loss trains the
                                         # read-out) enters x_prompt as one more token; needs scene_dim > 0
    progress_classes: int = 0            # > 0: a linear read-out of the backbone's memory tokens predicts the
                                         # task stage reached so far (one of this many), trained with
                                         # stage.progress_weight from stage 1 on; 0 = none
    grounding_head: bool = False         # a linear read-out of the backbone's word tokens predicts where the
                                         # object a phrase names is (stage.grounding_weight); needs scene_dim
    recall_head: bool = False            # a linear read-out of the backbone's memory tokens predicts where the
                                         # object the memory must name is now (stage.recall_weight); needs
                                         # scene_dim

    def __post_init__(self):
        self.views = tuple(self.views)
        problems = []
        if not self.views or any(v not in VIEWS for v in self.views) or len(set(self.views)) != len(self.views):
            problems.append(f"views must be distinct names from {VIEWS}, got {self.views}")
        for name in ("state_dim", "action_dim", "chunk_size", "max_words", "vision_depth", "depth", "head_depth",
                     "flow_steps", "image_size", "patch_size", "vision_width", "vision_heads", "width", "heads"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("mlp_ratio", "step_period", "flow_time_alpha", "flow_time_beta"):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("scene_dim", "progress_classes"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if problems:  # the checks below divide by these
            raise ValueError("; ".join(problems))
        if self.image_size % self.patch_size:
            problems.append(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for w, h in (("vision_width", "vision_heads"), ("width", "heads")):
            if getattr(self, w) % getattr(self, h):
                problems.append(f"{w} {getattr(self, w)} is not divisible by {h} {getattr(self, h)}")
        if self.width % 2:
            problems.append(f"width must be even (sinusoidal encodings), got {self.width}")
        if self.stem not in STEMS:
            problems.append(f"stem must be one of {STEMS}, got {self.stem!r}")
        if self.stem == "conv" and self.patch_size & (self.patch_size - 1):
            problems.append(f"stem 'conv' halves the image per layer: patch_size must be a power of 2, got {self.patch_size}")
        if self.action_head not in ACTION_HEADS:
            problems.append(f"action_head must be one of {ACTION_HEADS}, got {self.action_head!r}")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def tokens_per_view(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["views"] = list(self.views)
        return out

    @classmethod
    def from_dict(cls, values: dict) -> "NativeMemConfig":
        return from_dict(cls, values)


__all__ = ["NativeMemConfig", "from_dict"]
