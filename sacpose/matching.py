"""Soft assignment between two sets of features with a dustbin (SuperGlue's optimal transport).

A row softmax lets every query cell match something, however unlike it is to every reference
cell, and lets many query cells pile onto one reference cell. Sinkhorn normalisation of the
score matrix, augmented by a dustbin row and column with one learned score, makes the assignment
doubly stochastic: a cell that is occluded in the other view, or background, sends its mass to
the dustbin, and a reference cell taken by one query cell is less available to the others. The
mass a query row keeps off the dustbin is its matchability, the weight wSVD needs
(``model.matcher: sinkhorn``; Sarlin et al., SuperGlue, CVPR 2020, sec. 3.2).
"""

from __future__ import annotations

import math

import torch


def log_optimal_transport(scores: torch.Tensor, dustbin: torch.Tensor, iters: int) -> torch.Tensor:
    """scores (B, M, N), dustbin score () -> log assignment (B, M + 1, N + 1), rows and columns
    of real cells summing to 1, the dustbins to the other side's count (log-space Sinkhorn)."""
    B, M, N = scores.shape
    bins_col = dustbin.expand(B, M, 1)
    bins_row = dustbin.expand(B, 1, N + 1)
    couplings = torch.cat([torch.cat([scores, bins_col], dim=-1), bins_row], dim=1)  # (B, M+1, N+1)
    norm = -math.log(M + N)
    log_mu = torch.cat([scores.new_full((M,), norm), scores.new_full((1,), math.log(N) + norm)])  # (M+1,)
    log_nu = torch.cat([scores.new_full((N,), norm), scores.new_full((1,), math.log(M) + norm)])  # (N+1,)
    u, v = torch.zeros_like(couplings[:, :, 0]), torch.zeros_like(couplings[:, 0, :])  # (B, M+1), (B, N+1)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(couplings + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(couplings + u[:, :, None], dim=1)
    return couplings + u[:, :, None] + v[:, None, :] - norm  # (B, M+1, N+1)
