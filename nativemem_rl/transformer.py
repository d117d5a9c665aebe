"""Pre-norm transformer blocks on ``scaled_dot_product_attention``, shared by the ViT, the VLA and its action head.

Masks follow SDPA's boolean convention: ``True`` = this key takes part. A
key-padding mask ``[B, S]`` is broadcast to ``[B, 1, 1, S]`` (all heads, all
queries); a masked key gets exactly zero attention weight.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def key_padding(valid: torch.Tensor | None) -> torch.Tensor | None:
    """[B, S] bool (True = real token) -> SDPA mask [B, 1, 1, S], or None when every key is real."""
    if valid is None or bool(valid.all()):
        return None
    return valid[:, None, None, :]


def sinusoidal(x: torch.Tensor, dim: int, *, min_period: float, max_period: float) -> torch.Tensor:
    """[...] float -> [..., dim] sin/cos features with periods spaced geometrically in [min_period, max_period]."""
    if dim % 2:
        raise ValueError(f"sinusoidal embedding dim must be even, got {dim}")
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=x.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** fraction
    angle = x.float()[..., None] * (2 * math.pi / period)
    return torch.cat([angle.sin(), angle.cos()], -1)


class Attention(nn.Module):
    """Multi-head attention; self-attention when ``context`` is None."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"width {width} is not divisible by heads {heads}")
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        context = x if context is None else context
        b, n, w = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        k, v = self.kv(context).view(b, context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, w))


class MLP(nn.Sequential):
    def __init__(self, width: int, ratio: float):
        hidden = int(width * ratio)
        super().__init__(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, width))


class Block(nn.Module):
    """x + attn(norm x) [+ cross-attn(norm x, context)] + mlp(norm x)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, *, cross: bool = False):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(width), Attention(width, heads)
        self.cross = cross
        if cross:
            self.norm_cross, self.cross_attn = nn.LayerNorm(width), Attention(width, heads)
        self.norm2, self.mlp = nn.LayerNorm(width), MLP(width, mlp_ratio)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None, context: torch.Tensor | None = None,
                context_mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask=mask)
        if self.cross:
            x = x + self.cross_attn(self.norm_cross(x), context, mask=context_mask)
        return x + self.mlp(self.norm2(x))
