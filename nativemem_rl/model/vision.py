"""The VLA's vision encoder: a small ViT over one camera view, returning patch tokens.

The stem maps pixels to the patch grid: ``"patch"`` is the ViT's single linear
patch embedding; ``"conv"`` a stack of stride-2 3x3 convolutions down to the
same grid (the "early convolutions" ViT of Xiao et al. 2021). On the cpu-small
data the conv stem fitted more slowly than the patch stem (docs/RESULTS.md), so
the presets keep "patch". The position embedding is learned and starts as fixed
2-D sin/cos features of each patch's row and column.

``embed`` turns uint8 images into the patch-token sequence P (patchify + learned
position embedding); ``encode`` runs the transformer over any token sequence.
The split lets the memory tokenizer prepend its query to P before the same
transformer runs (paper eq. 4).
"""

from __future__ import annotations

import torch
from torch import nn

from .transformer import Block, sinusoidal


def grid_position_embedding(side: int, width: int) -> torch.Tensor:
    """[1, side^2, width] fixed 2-D sin/cos features of each patch's row and column (as MAE's ViT), the
    learned position embedding's starting point: where a patch lies is known before any training."""
    if width % 4:
        return torch.randn(1, side * side, width) * 0.02
    cells = torch.arange(side, dtype=torch.float32)
    row, col = torch.meshgrid(cells, cells, indexing="ij")
    feats = [sinusoidal(c.reshape(-1), width // 2, min_period=2.0, max_period=4.0 * side) for c in (row, col)]
    return torch.cat(feats, -1)[None] * 0.1


def conv_stem(patch_size: int, width: int) -> nn.Sequential:
    """3 -> width channels, each stride-2 3x3 convolution halving the side until it shrank by patch_size."""
    layers, channels = [], 3
    for i in range(patch_size.bit_length() - 1):
        out = min(width, 32 * 2 ** i)
        layers += [nn.Conv2d(channels, out, kernel_size=3, stride=2, padding=1), nn.GELU()]
        channels = out
    return nn.Sequential(*layers, nn.Conv2d(channels, width, kernel_size=1))


class VisionEncoder(nn.Module):
    """ViT: [N, 3, H, W] uint8 (or float in [0, 1]) -> patch tokens [N, P, width], P = (H / patch)^2."""

    def __init__(self, *, image_size: int = 64, patch_size: int = 16, width: int = 128, depth: int = 4,
                 heads: int = 4, mlp_ratio: float = 4.0, stem: str = "patch"):
        super().__init__()
        if image_size % patch_size:
            raise ValueError(f"image_size {image_size} is not a multiple of patch_size {patch_size}")
        self.image_size, self.patch_size, self.width = image_size, patch_size, width
        self.num_patches = (image_size // patch_size) ** 2
        if stem == "patch":
            self.patchify = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        elif stem == "conv":
            self.patchify = conv_stem(patch_size, width)
        else:
            raise ValueError(f"stem must be 'patch' or 'conv', got {stem!r}")
        self.position = nn.Parameter(grid_position_embedding(image_size // patch_size, width))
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
