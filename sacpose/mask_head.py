"""Mask predictor g (paper eq. 2-4): one self-attention block and a linear layer to per-pixel logits.

Each image's features are multiplied by its OWN predicted mask, F' = F^(L) (.) M (the paper's
F'_r = F_q (.) M_r is a typo). The per-patch soft mask is the mean foreground probability of the
patch's pixels, so the features are weighted by how much of each patch is object.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .attention import Block, layer_norm
from .config import ModelConfig
from .rope import RoPE2D


def unpatchify(x: torch.Tensor, grid: int, patch: int) -> torch.Tensor:
    """(B, N, p*p) per-patch pixel values -> (B, 1, S, S) image, N = grid^2 in row-major order."""
    B = x.shape[0]
    x = x.view(B, grid, grid, patch, patch)  # (B, gh, gw, p, p)
    return x.permute(0, 1, 3, 2, 4).reshape(B, 1, grid * patch, grid * patch)


class MaskHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.grid, self.patch = cfg.grid_size, cfg.patch_size
        self.block = Block(cfg.embed_dim, cfg.interaction_heads, cfg.mlp_ratio)
        self.norm = layer_norm(cfg.embed_dim)
        self.head = nn.Linear(cfg.embed_dim, cfg.patch_size ** 2)
        self.rope = RoPE2D(cfg.embed_dim // cfg.interaction_heads, cfg.rope_base)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (B, N, C), pos (N, 2) -> mask logits (B, 1, S, S), soft patch mask (B, N, 1) in [0, 1]."""
        logits = self.head(self.norm(self.block(x, self.rope(pos))))  # (B, N, p*p)
        patch_mask = torch.sigmoid(logits).mean(dim=-1, keepdim=True)  # (B, N, 1)
        return unpatchify(logits, self.grid, self.patch), patch_mask
