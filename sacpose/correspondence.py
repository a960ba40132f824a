"""Structure-aware correspondence estimation (paper sec. 3.4, eq. 9-10).

Blocks of (RoPE self-attention among the query keypoints, RoPE cross-attention to the reference
keypoints, MLP). RoPE positions come from the keypoint coordinates: query keypoints rotate by
their own positions and reference keypoints by theirs (the paper's R(X_kpt,q) on the reference
side is read as a typo; CroCo's decoder does the same). The reference keypoint features are
keys and values only; they are not updated. `model.self_attention` / `model.cross_attention`
switch the two attentions off for the ablations.

Keypoint encoder (`model.keypoint_encoder`, as in SuperGlue): before the blocks, every keypoint's
feature gets an MLP embedding of its sinusoidally encoded (u, v) added. RoPE only rotates
queries and keys, so without it no absolute position reaches the values: a query keypoint could
find its match but not read where in the reference image that match is, which is what the
reference-frame point x^R has to encode.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .attention import CrossBlock, Mlp, layer_norm
from .config import ModelConfig
from .rope import RoPE2D, uv_to_positions


def positional_encoding(x: torch.Tensor, n_freqs: int) -> torch.Tensor:
    """(..., D) -> (..., D + 2 D n_freqs): [x, sin(2^k pi x), cos(2^k pi x)] for k < n_freqs."""
    freqs = (2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)) * math.pi  # (F,)
    ang = (x[..., None] * freqs).flatten(-2)  # (..., D F)
    return torch.cat([x, ang.sin(), ang.cos()], dim=-1)


class CorrespondenceEstimator(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.grid = cfg.grid_size
        self.blocks = nn.ModuleList([
            CrossBlock(cfg.embed_dim, cfg.correspondence_heads, cfg.mlp_ratio,
                       self_attention=cfg.self_attention, cross_attention=cfg.cross_attention, cross_rope=cfg.cross_rope)
            for _ in range(cfg.correspondence_depth)])
        self.norm = layer_norm(cfg.embed_dim)
        self.rope = RoPE2D(cfg.embed_dim // cfg.correspondence_heads, cfg.rope_base)
        self.pe_freqs = cfg.pe_freqs
        self.encoder = Mlp(2 + 4 * cfg.pe_freqs, cfg.embed_dim, cfg.embed_dim) if cfg.keypoint_encoder else None

    def forward(self, f_q: torch.Tensor, uv_q: torch.Tensor, f_r: torch.Tensor, uv_r: torch.Tensor) -> torch.Tensor:
        """Query keypoints f_q (B, K, C) at uv_q (B, K, 2); reference f_r (B, K', C) at uv_r -> (B, K, C)."""
        rope_q = self.rope(uv_to_positions(uv_q, self.grid, self.grid))  # (B, 1, K, hs)
        rope_r = self.rope(uv_to_positions(uv_r, self.grid, self.grid))  # (B, 1, K', hs)
        if self.encoder is not None:
            f_q = f_q + self.encoder(positional_encoding(2.0 * uv_q - 1.0, self.pe_freqs))  # (B, K, C)
            f_r = f_r + self.encoder(positional_encoding(2.0 * uv_r - 1.0, self.pe_freqs))  # (B, K', C)
        for blk in self.blocks:
            f_q = blk(f_q, f_r, rope_q, rope_r)  # (B, K, C)
        return self.norm(f_q)
