"""Reconstruction decoder f(X_kpt, F_kpt) (paper sec. 3.3): the image from keypoints alone.

1. Gaussian splat: each keypoint feature is spread over the patch grid with a Gaussian of
   sigma `splat_sigma` (in [0, 1] image units) around its coordinate. Where the splatted mass
   reaches 1 the grid holds the weighted mean of the nearby keypoint features; where it is below
   1 the remainder is filled with the mean keypoint feature.
2. Upsampling conv decoder: log2(patch_size) stages of (x2 nearest upsample, 3x3 conv, GELU),
   halving channels (min 16), then a 3x3 conv to RGB and a sigmoid: (B, 3, S, S) in [0, 1].
The reconstruction loss (masked MSE + optional VGG19 perceptual term) is in `sacpose.losses`.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn

from .config import ModelConfig


def gaussian_splat(uv: torch.Tensor, feats: torch.Tensor, grid_uv: torch.Tensor, sigma: float) -> torch.Tensor:
    """uv (B, K, 2), feats (B, K, C), grid_uv (N, 2) patch centres -> grid features (B, N, C)."""
    d2 = (uv[:, :, None, :] - grid_uv[None, None]).square().sum(-1)  # (B, K, N)
    w = torch.exp(-d2 / (2.0 * sigma * sigma))  # (B, K, N)
    mass = w.sum(dim=1)[..., None]  # (B, N, 1)
    splat = w.mT @ feats  # (B, N, C)
    mean = feats.mean(dim=1, keepdim=True)  # (B, 1, C)
    return splat / mass.clamp_min(1.0) + (1.0 - mass).clamp_min(0.0) * mean


class ReconstructionDecoder(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.grid, self.sigma = cfg.grid_size, cfg.splat_sigma
        ch = cfg.decoder_dim
        self.proj = nn.Conv2d(cfg.embed_dim, ch, kernel_size=1)
        stages = []
        for _ in range(int(math.log2(cfg.patch_size))):
            out = max(ch // 2, 16)
            stages += [nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(ch, out, 3, padding=1), nn.GELU()]
            ch = out
        self.up = nn.Sequential(*stages)
        self.to_rgb = nn.Conv2d(ch, 3, kernel_size=3, padding=1)

    def forward(self, uv: torch.Tensor, feats: torch.Tensor, grid_uv: torch.Tensor) -> torch.Tensor:
        """uv (B, K, 2), feats (B, K, C), grid_uv (N, 2) -> RGB (B, 3, S, S) in [0, 1]."""
        B, _, C = feats.shape
        g = gaussian_splat(uv, feats, grid_uv, self.sigma)  # (B, N, C)
        g = g.mT.reshape(B, C, self.grid, self.grid)  # (B, C, gh, gw)
        return torch.sigmoid(self.to_rgb(self.up(self.proj(g))))  # (B, 3, S, S)
