"""The VLA's vision encoder: a small ViT over one camera view, returning patch tokens.

``embed`` turns uint8 images into the patch-token sequence P (patchify + learned
position embedding); ``encode`` runs the transformer over any token sequence.
The split lets the memory tokenizer prepend its query to P before the same
transformer runs (paper eq. 4).
"""

from __future__ import annotations

import torch
from torch import nn

from .transformer import Block


class VisionEncoder(nn.Module):
    """ViT: [N, 3, H, W] uint8 (or float in [0, 1]) -> patch tokens [N, P, width], P = (H / patch)^2."""

    def __init__(self, *, image_size: int = 64, patch_size: int = 16, width: int = 128, depth: int = 4,
                 heads: int = 4, mlp_ratio: float = 4.0):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.image_size, self.patch_size, self.width = image_size, patch_size, width
        self.num_patches = (image_size // patch_size) ** 2
        self.patchify = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        self.position = nn.Parameter(torch.randn(1, self.num_patches, width) * 0.02)
        self.blocks = nn.ModuleList(Block(width, heads, mlp_ratio) for _ in range(depth))
        self.norm = nn.LayerNorm(width)

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        """Patch tokens before the transformer: [N, 3, H, W] -> [N, P, width]."""
        if images.shape[-2:] != (self.image_size, self.image_size):
            raise ValueError(f"expected {self.image_size}x{self.image_size} images, got {tuple(images.shape[-2:])}")
        x = images.float() / 255.0 if images.dtype == torch.uint8 else images.float()
        x = (x - 0.5) / 0.5
        return self.patchify(x).flatten(2).transpose(1, 2) + self.position

    def encode(self, tokens: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            tokens = block(tokens)
        return self.norm(tokens)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.encode(self.embed(images))
