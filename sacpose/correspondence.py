"""Structure-aware correspondence estimation (paper sec. 3.4, eq. 9-10).

Blocks of (RoPE self-attention among the query keypoints, RoPE cross-attention to the reference
keypoints, MLP). RoPE positions come from the keypoint coordinates: query keypoints rotate by
their own positions and reference keypoints by theirs (the paper's R(X_kpt,q) on the reference
side is read as a typo; CroCo's decoder does the same). The reference keypoint features are
keys and values only; they are not updated. `model.self_attention` / `model.cross_attention`
switch the two attentions off for the ablations.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .attention import CrossBlock, layer_norm
from .config import ModelConfig
from .rope import RoPE2D, uv_to_positions


class CorrespondenceEstimator(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.grid = cfg.grid_size
        self.blocks = nn.ModuleList([
            CrossBlock(cfg.embed_dim, cfg.correspondence_heads, cfg.mlp_ratio,
                       self_attention=cfg.self_attention, cross_attention=cfg.cross_attention)
            for _ in range(cfg.correspondence_depth)])
        self.norm = layer_norm(cfg.embed_dim)
        self.rope = RoPE2D(cfg.embed_dim // cfg.correspondence_heads, cfg.rope_base)

    def forward(self, f_q: torch.Tensor, uv_q: torch.Tensor, f_r: torch.Tensor, uv_r: torch.Tensor) -> torch.Tensor:
        """Query keypoints f_q (B, K, C) at uv_q (B, K, 2); reference f_r (B, K', C) at uv_r -> (B, K, C)."""
        rope_q = self.rope(uv_to_positions(uv_q, self.grid, self.grid))  # (B, 1, K, hs)
        rope_r = self.rope(uv_to_positions(uv_r, self.grid, self.grid))  # (B, 1, K', hs)
        for blk in self.blocks:
            f_q = blk(f_q, f_r, rope_q, rope_r)  # (B, K, C)
        return self.norm(f_q)
