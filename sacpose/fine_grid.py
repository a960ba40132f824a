"""Correspondence cells finer than the token grid (``model.match_grid``).

At 64 px a 4x4 token grid leaves about ten patches on the object, of which a query image shares
four or five with its reference: too few correspondences for a stable wSVD, and each a quarter
of the object wide. Running the transformer at 8x8 tokens costs 4x per step (docs/probes.md).
Instead the correspondences live on the conv stem's finer map (stride 8 at match_grid 8): each
cell's feature is an MLP of [its stem feature (local appearance), the bilinearly upsampled token
feature (context, and for the query side what the correspondence module found in the
reference), a sinusoidal code of its (u, v)]. The pose head then matches, lifts and solves over
match_grid^2 cells instead of grid^2 tokens, as LoFTR refines coarse matches on a finer map.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import CrossBlock, Mlp, layer_norm
from .config import ModelConfig
from .correspondence import positional_encoding
from .rope import RoPE2D, uv_to_positions


def cell_centres(cells: int) -> torch.Tensor:
    """(cells^2, 2) (u, v) centres of a cells x cells grid in [0, 1], row-major."""
    centres = (torch.arange(cells, dtype=torch.float32) + 0.5) / cells
    v, u = torch.meshgrid(centres, centres, indexing="ij")
    return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)


def cell_mlp_local(mlp: Mlp, stem_map: torch.Tensor, stem_width: int, coarse_dim: int,
                   code: torch.Tensor | None) -> torch.Tensor:
    """The first layer of a cell MLP over [stem feature | upsampled coarse feature | position code]
    on each cell's own inputs, with its bias: stem_map (B, Cs, g, g), code (M, P) or None -> (B, M, H)."""
    w = mlp.fc1.weight  # (H, Cs + C [+ P]): [stem | coarse | position] columns
    x = F.linear(stem_map.flatten(2).transpose(1, 2), w[:, :stem_width], mlp.fc1.bias)  # (B, M, H)
    if code is not None:
        x = x + F.linear(code, w[:, stem_width + coarse_dim:])  # (M, H) broadcast over B
    return x


def cell_mlp(mlp: Mlp, norm: nn.Module, local: torch.Tensor, coarse: torch.Tensor, coarse_side: int,
             cells: int, stem_width: int) -> torch.Tensor:
    """local (B, M, H) from :func:`cell_mlp_local`, coarse (B, n, C) on a coarse_side^2 grid -> (B, M, out).

    The first layer's coarse columns run on the n coarse rows before the bilinear upsampling rather
    than on the M cells after it: bilinear weights sum to one, so the two are equal, with M / n
    times fewer rows."""
    B, _, C = coarse.shape
    h = F.linear(coarse, mlp.fc1.weight[:, stem_width:stem_width + C])  # (B, n, H)
    h = h.transpose(1, 2).reshape(B, -1, coarse_side, coarse_side)  # (B, H, side, side)
    up = F.interpolate(h, size=cells, mode="bilinear", align_corners=False)  # (B, H, g, g)
    hidden = local + up.flatten(2).transpose(1, 2)  # (B, M, H) = fc1([stem, up(coarse), code])
    return norm(mlp.fc2(mlp.act(hidden)))  # (B, M, out)


class FineGrid(nn.Module):
    def __init__(self, cfg: ModelConfig, stem_width: int):
        super().__init__()
        self.grid, self.cells, self.pe_freqs = cfg.grid_size, cfg.match_grid, cfg.pe_freqs
        C = self.dim = cfg.embed_dim
        self.stem_width = stem_width
        self.position = cfg.cell_position
        self.mlp = Mlp(stem_width + C + (2 + 4 * cfg.pe_freqs if self.position else 0), C, C)
        self.norm = layer_norm(C)
        self.register_buffer("uv", cell_centres(cfg.match_grid), persistent=False)  # (M, 2)
        # the fine blocks do the correspondence module's cross-image work: its ablation switches apply here too
        self.blocks = nn.ModuleList([CrossBlock(C, cfg.correspondence_heads, cfg.mlp_ratio, self_attention=cfg.self_attention,
                                                cross_attention=cfg.cross_attention, cross_rope=cfg.cross_rope)
                                     for _ in range(cfg.fine_depth)])
        if cfg.fine_depth:
            self.rope, self.refine_norm = RoPE2D(C // cfg.correspondence_heads, cfg.rope_base), layer_norm(C)

    def local(self, stem_map: torch.Tensor) -> torch.Tensor:
        """stem_map (B, Cs, g, g) -> (B, M, H): the MLP's first layer on each cell's own inputs (its stem
        feature and position code) with its bias; computed once per image, shared by both calls of forward."""
        code = positional_encoding(2.0 * self.uv - 1.0, self.pe_freqs) if self.position else None  # (M, 2 + 4 F)
        return cell_mlp_local(self.mlp, stem_map, self.stem_width, self.dim, code)

    def forward(self, local: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        """local (B, M, H) from ``local``, tokens (B, N, C) on the token grid -> cell features (B, M, C):
        the MLP of [stem feature, bilinearly upsampled token, position code] (:func:`cell_mlp`)."""
        return cell_mlp(self.mlp, self.norm, local, tokens, self.grid, self.cells, self.stem_width)  # (B, M, C)

    def refine(self, query_cells: torch.Tensor, ref_cells: torch.Tensor) -> torch.Tensor:
        """(D, M, C) query cells attend to themselves and to the reference cells (D, M, C) -> (D, M, C)."""
        if not self.blocks:
            return query_cells
        rope = self.rope(uv_to_positions(self.uv, self.cells, self.cells))  # cells share one grid
        for blk in self.blocks:
            query_cells = blk(query_cells, ref_cells, rope, rope)
        return self.refine_norm(query_cells)


def cell_mask(mask_logits: torch.Tensor, cells: int) -> torch.Tensor:
    """(B, 1, S, S) mask logits -> (B, 1, cells, cells) predicted object fraction per cell."""
    return F.adaptive_avg_pool2d(torch.sigmoid(mask_logits), cells)


