"""Sparse refinement of the cell matches on the conv stem's next finer map (``model.refine_grid``).

Dense 16x16 cells matched better than 8x8 at equal steps (2.3 deg on unseen categories in the
third stop, docs/probes.md) but cost 2x a step, most of it the 256 x 256 match matrix. As LoFTR's
fine level follows its coarse matches, each query sub-cell (a quarter of an 8x8 cell) is matched
here only among the W x W reference sub-cells around the 2 x 2 sub-cells of its cell's best coarse
match: 256 x W^2 logits instead of 256 x 256. A sub-cell's feature is an MLP of [its stem feature,
the bilinearly upsampled cell above it (on the query side the cell as matched, carrying what the
fine blocks found in the reference), a code of its (u, v)]; its point comes from a monocular MLP as
a cell's does; x^R is the soft match's mean of the window's points, and the rotation is the wSVD
over the sub-cells, each weighted by its cell's confidence and its predicted object fraction.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import Mlp, layer_norm
from .config import ModelConfig
from .correspondence import positional_encoding
from .fine_grid import cell_centres, cell_mlp, cell_mlp_local
from .geometry import weighted_svd_rotation
from .interaction import swap_pair


def parent_cells(cells: int, coarse: int) -> torch.Tensor:
    """(cells^2,) index of the coarse cell (row-major on coarse x coarse) holding each sub-cell."""
    r = torch.arange(cells) // (cells // coarse)  # (cells,)
    return (r[:, None] * coarse + r[None, :]).reshape(-1)


def window_cells(best: torch.Tensor, coarse: int, cells: int, window: int) -> torch.Tensor:
    """best (...,) coarse cell indices -> (..., window^2) row-major sub-cell indices of the window x window
    block centred on that cell's sub-cells, shifted inside the grid at its borders."""
    f = cells // coarse
    row, col = best // coarse, best % coarse
    top = (row * f - (window - f) // 2).clamp(0, cells - window)  # (...,)
    left = (col * f - (window - f) // 2).clamp(0, cells - window)
    steps = torch.arange(window, device=best.device)
    index = (top[..., None, None] + steps[:, None]) * cells + (left[..., None, None] + steps[None, :])
    return index.flatten(-2)  # (..., W^2)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x (D, M, F), index (D, K, W) into its rows -> (D, K, W, F)."""
    D, K, W = index.shape
    rows = x.gather(1, index.reshape(D, K * W, 1).expand(-1, -1, x.shape[-1]))  # (D, K W, F)
    return rows.view(D, K, W, x.shape[-1])


class SubCellRefinement(nn.Module):
    def __init__(self, cfg: ModelConfig, stem_width: int):
        super().__init__()
        self.coarse, self.cells, self.window = cfg.match_grid, cfg.refine_grid, cfg.refine_window
        self.tau, self.stem_width, self.coarse_dim = cfg.match_tau, stem_width, cfg.embed_dim
        self.svd_floor, self.svd_centre = cfg.svd_gradient_floor, cfg.svd_centre
        R = cfg.refine_dim
        uv = cell_centres(self.cells)  # (M, 2)
        code = positional_encoding(2.0 * uv - 1.0, cfg.pe_freqs)  # (M, P)
        self.register_buffer("uv", uv, persistent=False)
        self.register_buffer("code", code, persistent=False)
        self.register_buffer("parent", parent_cells(self.cells, self.coarse), persistent=False)  # (M,)
        self.mlp = Mlp(stem_width + cfg.embed_dim + code.shape[-1], R, R)
        self.norm = layer_norm(R)
        self.mono = Mlp(R + code.shape[-1], R, 3)  # each sub-cell's surface point about the object's centre
        self.to_query, self.to_key = nn.Linear(R, R), nn.Linear(R, R)

    def local(self, stem_map: torch.Tensor) -> torch.Tensor:
        """stem_map (B, Cs, g, g) at refine_grid -> (B, M, R): the cell MLP's share of each sub-cell's own inputs."""
        return cell_mlp_local(self.mlp, stem_map, self.stem_width, self.coarse_dim, self.code)

    def forward(self, local: torch.Tensor, query_cells: torch.Tensor, image_cells: torch.Tensor,
                coarse_scores: torch.Tensor, coarse_conf: torch.Tensor, query_mask: torch.Tensor
                ) -> dict[str, torch.Tensor]:
        """local (2B, M, R) from ``local``; query_cells (D, m, C) the query cells as matched, image_cells
        (2B, m, C) each image's own cells; coarse_scores (D, m, m) the cell match scores, coarse_conf (D, m)
        their confidence; query_mask (D, M) each query sub-cell's predicted object fraction.
        -> dR (D, 3, 3) over the sub-cells, their points (D, M, 3), confidence (D, M), window (D, M, W^2)
        and match logits over it (D, M, W^2)."""
        D = query_cells.shape[0]
        own = cell_mlp(self.mlp, self.norm, local, image_cells, self.coarse, self.cells, self.stem_width)  # (2B, M, R)
        points = self.mono(torch.cat([own, self.code.expand(len(own), -1, -1)], dim=-1))  # (2B, M, 3)
        x_q, x_ref = points[:D], swap_pair(points)[:D]  # (D, M, 3)
        matched = cell_mlp(self.mlp, self.norm, local[:D], query_cells, self.coarse, self.cells, self.stem_width)
        q = F.normalize(self.to_query(matched), dim=-1)  # (D, M, R)
        k = F.normalize(self.to_key(swap_pair(own)[:D]), dim=-1)  # (D, M, R)
        best = coarse_scores.detach().argmax(dim=-1)  # (D, m) each query cell's best reference cell
        window = window_cells(best[:, self.parent], self.coarse, self.cells, self.window)  # (D, M, W^2)
        # all M x M similarities in one matmul, then the window's: cheaper on a CPU than gathering
        # W^2 keys per sub-cell (D M W^2 R floats, and their scatter in the backward)
        logits = (q @ k.mT).gather(2, window) / self.tau  # (D, M, W^2)
        x_r = torch.einsum("dmw,dmwk->dmk", logits.softmax(dim=-1), gather_rows(x_ref, window))  # (D, M, 3)
        conf = coarse_conf[:, self.parent] * query_mask  # (D, M)
        dR = weighted_svd_rotation(x_q, x_r, conf, eps=self.svd_floor, centre=self.svd_centre)  # (D, 3, 3)
        return {"dR": dR, "refine_points_query": x_q, "refine_points_ref": x_r, "refine_confidence": conf,
                "refine_window": window, "refine_logits": logits}
