"""Feature interaction (paper eq. 1): L blocks of self-attention, cross-attention and MLP.

Both images run through the same blocks (shared parameters). They are stacked on the batch
axis, query images first: x (2B, N, C) = [F_q; F_r]. In block l each image cross-attends to the
other image's features of layer l-1 (`swap_pair`), as in F_q^(l) = MHCA(F~_q, F_r^(l-1)) + F~_q.
RoPE on the patch positions in both attentions.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .attention import CrossBlock
from .config import ModelConfig
from .rope import RoPE2D


def swap_pair(x: torch.Tensor) -> torch.Tensor:
    """[a; b] -> [b; a] on the batch axis: each image's partner in a stacked (2B, ...) batch."""
    a, b = x.chunk(2, dim=0)
    return torch.cat([b, a], dim=0)


class FeatureInteraction(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.blocks = nn.ModuleList([CrossBlock(cfg.embed_dim, cfg.interaction_heads, cfg.mlp_ratio, cross_rope=cfg.cross_rope)
                                     for _ in range(cfg.interaction_depth)])
        self.rope = RoPE2D(cfg.embed_dim // cfg.interaction_heads, cfg.rope_base)

    def forward(self, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """x (2B, N, C) stacked [query; reference], pos (N, 2) -> (2B, N, C)."""
        rope = self.rope(pos)
        for blk in self.blocks:
            x = blk(x, swap_pair(x), rope, rope)  # (2B, N, C)
        return x
