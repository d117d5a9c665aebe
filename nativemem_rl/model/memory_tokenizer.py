"""The native memory tokenizer (paper section 3.2): one token per frame-view.

    [q̂, P̂] = E_mem([q_mem, P])        (eq. 4)

``E_mem`` starts as a copy of the VLA's own vision encoder and ``q_mem`` is a
learnable query prepended to the patch tokens P of one frame-view; the output
at the query position, q̂, is the frame-view's summary (D = vision width). The
projection ``W_mem`` (eq. 5) and the memory BOS token ``b_mem`` (eq. 6) belong to
the policy, so a tokenizer frozen after stage 1 keeps producing the q̂ cached for
stage 2. Takes uint8 images ``[..., 3, H, W]``, so it plugs into ``MemoryTokens``.

``pool="mean"`` is the "w/o stage 1" ablation: the mean of the encoder's patch
outputs (no query, nothing learned) stands in for q̂.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from .vision import VisionEncoder


POOLS = ("query", "mean")


class MemoryTokenizer(nn.Module):
    def __init__(self, encoder: VisionEncoder, pool: str = "query"):
        super().__init__()
        if pool not in POOLS:
            raise ValueError(f"tokenizer pool must be one of {POOLS}, got {pool!r}")
        self.encoder = encoder                                             # E_mem
        self.query = nn.Parameter(torch.randn(1, 1, encoder.width) * 0.02)  # q_mem
        self.pool = pool

    @classmethod
    def from_policy(cls, policy, pool: str = "query") -> "MemoryTokenizer":
        """E_mem initialised from the VLA vision encoder (a copy: the VLA's own stays as it is)."""
        return cls(copy.deepcopy(policy.vision), pool)

    @property
    def token_dim(self) -> int:
        return self.encoder.width

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """[..., 3, H, W] frame-views -> [..., D] memory summaries q̂."""
        batch = images.shape[:-3]
        patches = self.encoder.embed(images.reshape(-1, *images.shape[-3:]))  # P
        if self.pool == "mean":
            return self.encoder.encode(patches).mean(1).reshape(*batch, -1)
        query = self.query.expand(patches.shape[0], -1, -1)
        out = self.encoder.encode(torch.cat([query, patches], 1))            # [q̂, P̂] = E_mem([q_mem, P])
        return out[:, 0].reshape(*batch, -1)                                  # q̂
