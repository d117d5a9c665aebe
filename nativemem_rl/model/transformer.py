"""Pre-norm transformer blocks on ``scaled_dot_product_attention``, shared by the ViT, the VLA and its action head.

Masks follow SDPA's boolean convention: ``True`` = this key takes part. A
key-padding mask ``[B, S]`` is broadcast to ``[B, 1, 1, S]`` (all heads, all
queries); a masked key gets exactly zero attention weight.

``reuse_context_kv(module)`` lets every cross-attention inside ``module``
project a given context tensor to keys and values once per block: the flow
head's Euler steps all attend to the same backbone tokens, and recomputing
those K/V each step was most of the history-dependent cost of the head.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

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
        self._context_kv: dict | None = None  # {id(context): (context, version, k, v)} inside reuse_context_kv

    def keys_values(self, context: torch.Tensor):
        cache = self._context_kv
        if cache is not None:
            hit = cache.get(id(context))
            if hit is not None and hit[0] is context and hit[1] == context._version:
                return hit[2], hit[3]
        k, v = self.kv(context).view(context.shape[0], context.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        if cache is not None:
            cache[id(context)] = (context, context._version, k, v)
        return k, v

    def forward(self, x: torch.Tensor, context: torch.Tensor | None = None,
                mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, w = x.shape
        q = self.q(x).view(b, n, self.heads, -1).transpose(1, 2)
        if context is None:  # self-attention: x changes every call, nothing to reuse
            k, v = self.kv(x).view(b, n, 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        else:
            k, v = self.keys_values(context)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, n, w))


@contextmanager
def reuse_context_kv(module: nn.Module):
    """Inside this block, each cross-attention of ``module`` computes K/V of a context tensor once.

    Exactly the same numbers as without it (the same projection of the same
    tensor); a context changed in place is projected again. The cache is
    dropped on exit, so weights updated between blocks are never stale.
    """
    layers = [m for m in module.modules() if isinstance(m, Attention)]
    for layer in layers:
        layer._context_kv = {}
    try:
        yield
    finally:
        for layer in layers:
            layer._context_kv = None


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
