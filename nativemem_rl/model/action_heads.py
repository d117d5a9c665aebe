"""Action-chunk heads: flow matching (pi0.5's objective, default) and L1 chunk regression.

Both are a small transformer decoder over H action tokens that cross-attends to
the VLA backbone's tokens (the "action expert"), behind one interface:

- ``objective(context, valid, target, is_pad)`` -> per-sample loss ``[B]``
- ``sample(context, valid, random=...)`` -> chunk ``[B, H, A]``

The backbone runs once per chunk; only the decoder runs for each Euler step.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .config import NativeMemConfig
from .transformer import Block, key_padding, sinusoidal


def masked_mean(err: torch.Tensor, is_pad: torch.Tensor | None) -> torch.Tensor:
    """[B, H, A] elementwise loss -> [B], averaged over the chunk steps that are not padding."""
    if is_pad is None:
        return err.mean(dim=(-2, -1))
    keep = (~is_pad).to(err.dtype)[..., None].expand_as(err)
    return (err * keep).sum(dim=(-2, -1)) / keep.sum(dim=(-2, -1)).clamp_min(1.0)


class ChunkDecoder(nn.Module):
    """[B, H, W] action tokens + backbone context -> [B, H, A]."""

    def __init__(self, cfg: NativeMemConfig):
        super().__init__()
        self.position = nn.Parameter(torch.randn(1, cfg.chunk_size, cfg.width) * 0.02)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio, cross=True)
                                    for _ in range(cfg.head_depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.out = nn.Linear(cfg.width, cfg.action_dim)

    def forward(self, tokens, context, valid):
        mask = key_padding(valid)
        x = tokens + self.position
        for block in self.blocks:
            x = block(x, context=context, context_mask=mask)
        return self.out(self.norm(x))


class FlowMatchingHead(nn.Module):
    """pi0 convention: x_t = t·ε + (1 - t)·a, the decoder predicts the velocity u = ε - a; t = 1 is pure noise."""

    def __init__(self, cfg: NativeMemConfig):
        super().__init__()
        self.cfg = cfg
        self.action_in = nn.Linear(cfg.action_dim, cfg.width)
        self.action_time = nn.Sequential(nn.Linear(2 * cfg.width, cfg.width), nn.SiLU(),
                                         nn.Linear(cfg.width, cfg.width))
        self.decoder = ChunkDecoder(cfg)
        self.time = torch.distributions.Beta(cfg.flow_time_alpha, cfg.flow_time_beta)

    def velocity(self, x_t, t, context, valid):
        time = sinusoidal(t, self.cfg.width, min_period=4e-3, max_period=4.0)[:, None].expand(-1, x_t.shape[1], -1)
        tokens = self.action_time(torch.cat([self.action_in(x_t), time], -1))
        return self.decoder(tokens, context, valid)

    def objective(self, context, valid, target, is_pad=None):
        b = target.shape[0]
        t = self.time.sample((b,)).to(target.device) * 0.999 + 0.001
        noise = torch.randn_like(target)
        x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * target
        v = self.velocity(x_t, t, context, valid)
        return masked_mean(F.mse_loss(v, noise - target, reduction="none"), is_pad)

    def sample(self, context, valid, *, random: bool = False):
        """Euler from t = 1 to 0. Deterministic sampling starts from the noise mean (zeros)."""
        b, steps = context.shape[0], self.cfg.flow_steps
        shape = (b, self.cfg.chunk_size, self.cfg.action_dim)
        x = torch.randn(shape, device=context.device) if random else context.new_zeros(shape)
        for i in range(steps):
            t = context.new_full((b,), 1.0 - i / steps)
            x = x - self.velocity(x, t, context, valid) / steps
        return x


class L1ChunkHead(nn.Module):
    """H learned queries -> chunk, trained with L1 (ACT's reconstruction term)."""

    def __init__(self, cfg: NativeMemConfig):
        super().__init__()
        self.cfg = cfg
        self.queries = nn.Parameter(torch.zeros(1, cfg.chunk_size, cfg.width))
        self.decoder = ChunkDecoder(cfg)

    def predict(self, context, valid):
        return self.decoder(self.queries.expand(context.shape[0], -1, -1), context, valid)

    def objective(self, context, valid, target, is_pad=None):
        return masked_mean(F.l1_loss(self.predict(context, valid), target, reduction="none"), is_pad)

    def sample(self, context, valid, *, random: bool = False):
        return self.predict(context, valid)


def make_action_head(cfg: NativeMemConfig) -> nn.Module:
    return FlowMatchingHead(cfg) if cfg.action_head == "flow" else L1ChunkHead(cfg)
