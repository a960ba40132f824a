"""Structure-aware keypoint extraction (paper sec. 3.3) and its two ablations.

learned (paper): N_kpt learnable queries Q with a learned position embedding are adapted to the
  image by blocks of (cross-attention to the masked patch features F', self-attention among the
  queries, FFN). Heatmap H = softmax over patches of cos(Q~, F') / tau; keypoint coordinate =
  soft-argmax of H over the patch centres, (u, v) in [0, 1]; keypoint feature = H-weighted
  pooling of F'.
dense (ablation): every patch is a keypoint (its centre and its feature).
random (ablation): N_kpt uniformly random points, features bilinearly sampled from F'. New
  points every training forward (torch's global RNG, seeded by the trainer); in eval mode a
  fixed generator (seed 0) so predictions are deterministic.

All extractors map (F' (B, N, C), patch centres (N, 2), patch mask M (B, N) in [0, 1]) to a
`Keypoints` tuple.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import Attention, CrossAttention, Mlp, layer_norm
from .config import ModelConfig

MASK_FLOOR = 1e-6  # log-mask floor: a zeroed patch gets e^-13.8 of a full patch's weight


class Keypoints(NamedTuple):
    uv: torch.Tensor  # (B, K, 2) image coordinates in [0, 1], u right, v down
    features: torch.Tensor  # (B, K, C)
    heatmap: Optional[torch.Tensor]  # (B, K, N) softmax over patches, learned extractor only


class KeypointBlock(nn.Module):
    """q = q + MHCA(LN(q + P), LN(F')); q = q + MHSA(LN(q + P)); q = q + FFN(LN(q))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1, self.norm_y = layer_norm(dim), layer_norm(dim)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm3 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, q: torch.Tensor, query_pos: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        q = q + self.cross_attn(self.norm1(q + query_pos), self.norm_y(feats))  # (B, K, C)
        q = q + self.attn(self.norm2(q + query_pos))
        return q + self.mlp(self.norm3(q))


class LearnedKeypoints(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.tau = cfg.keypoint_tau
        # Q (K, C) drawn N(0, 1) like nn.Embedding: distinct detectors from step 0 (a small init
        # makes all keypoints collapse onto one heatmap and stalls training).
        self.queries = nn.Parameter(torch.randn(cfg.n_kpt, cfg.embed_dim))
        self.query_pos = nn.Parameter(torch.randn(cfg.n_kpt, cfg.embed_dim))  # (K, C)
        self.blocks = nn.ModuleList([KeypointBlock(cfg.embed_dim, cfg.keypoint_heads, cfg.mlp_ratio)
                                     for _ in range(cfg.keypoint_depth)])
        self.norm = layer_norm(cfg.embed_dim)

    def forward(self, feats: torch.Tensor, grid_uv: torch.Tensor, patch_mask: torch.Tensor) -> Keypoints:
        B = feats.shape[0]
        # repeat, not expand: no views of parameters as module inputs (FlopCounterMode's tracker needs that)
        q, pos = self.queries.repeat(B, 1, 1), self.query_pos.repeat(B, 1, 1)  # (B, K, C) each
        for blk in self.blocks:
            q = blk(q, pos, feats)
        q = self.norm(q)  # image-specific detectors Q~
        sim = F.normalize(q, dim=-1) @ F.normalize(feats, dim=-1).mT  # (B, K, N) cosine similarity
        steer = torch.log(patch_mask.clamp_min(MASK_FLOOR))[:, None, :]  # (B, 1, N)
        heatmap = torch.softmax(sim / self.tau + steer, dim=-1)  # (B, K, N)
        uv = heatmap @ grid_uv  # (B, K, 2) soft-argmax
        return Keypoints(uv, heatmap @ feats, heatmap)  # features (B, K, C)


class DenseKeypoints(nn.Module):
    def forward(self, feats: torch.Tensor, grid_uv: torch.Tensor, patch_mask: torch.Tensor) -> Keypoints:
        uv = grid_uv.expand(feats.shape[0], -1, -1)  # (B, N, 2)
        return Keypoints(uv, feats, None)


def sample_features(feats: torch.Tensor, uv: torch.Tensor, grid: int) -> torch.Tensor:
    """Bilinear sample of patch features (B, N, C) at uv (B, K, 2) in [0, 1] -> (B, K, C)."""
    B, N, C = feats.shape
    fmap = feats.mT.reshape(B, C, grid, grid)  # (B, C, gh, gw)
    g = (2.0 * uv - 1.0)[:, :, None, :]  # (B, K, 1, 2) as (x, y) in [-1, 1]
    out = F.grid_sample(fmap, g, mode="bilinear", padding_mode="border", align_corners=False)
    return out[..., 0].mT  # (B, K, C)


class RandomKeypoints(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.n_kpt, self.grid = cfg.n_kpt, cfg.grid_size

    def forward(self, feats: torch.Tensor, grid_uv: torch.Tensor, patch_mask: torch.Tensor) -> Keypoints:
        B = feats.shape[0]
        gen = None if self.training else torch.Generator().manual_seed(0)
        uv = torch.rand(B, self.n_kpt, 2, generator=gen).to(feats)  # (B, K, 2)
        return Keypoints(uv, sample_features(feats, uv, self.grid), None)


def build_keypoint_extractor(cfg: ModelConfig) -> nn.Module:
    if cfg.keypoints == "learned":
        return LearnedKeypoints(cfg)
    if cfg.keypoints == "dense":
        return DenseKeypoints()
    return RandomKeypoints(cfg)
