"""2D rotary position embedding (RoPE) and the position contract of the model.

Positions are (y, x) in patch units, as in CroCo: patch (row i, column j) sits at (i, j), and a
keypoint at image coordinates (u, v) in [0, 1] (u right, v down) sits at (v * H - 1/2, u * W - 1/2),
so patch centres and keypoints share one continuous frame and RoPE works for both.

2D RoPE splits each head's channels into a y half and an x half and applies 1D RoPE (the
"rotate half" form) to each, with CroCo's frequencies 1 / base^(2k / (head_dim / 2)); attention
scores then depend only on the relative position of query and key (tests/test_rope.py).

Two parts, as in timm: `RoPE2D` caches the inverse frequencies and turns positions into
(cos, sin) once per forward; `apply_rope` rotates queries or keys inside every attention call.
"""

from __future__ import annotations

import torch
import torch.nn as nn

Rope = tuple[torch.Tensor, torch.Tensor]  # (cos, sin), each (..., 1, N, head_dim)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    """[x1, x2] -> [-x2, x1] on the last dimension."""
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def apply_rope(x: torch.Tensor, rope: Rope) -> torch.Tensor:
    """Rotate x (B, nh, N, hs) by the angles of its positions; rope from RoPE2D.forward."""
    cos, sin = rope
    y_half, x_half = x.chunk(2, dim=-1)  # (B, nh, N, hs/2) each
    rotated = torch.cat((_rotate_half(y_half), _rotate_half(x_half)), dim=-1)
    return x * cos + rotated * sin


class RoPE2D(nn.Module):
    """Positions (..., N, 2) as (y, x), continuous allowed -> (cos, sin), each (..., 1, N, head_dim)."""

    def __init__(self, head_dim: int, base: float = 100.0):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"RoPE2D: head_dim={head_dim} must be divisible by 4")
        half = head_dim // 2  # channels per axis
        inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, dtype=torch.float32) / half))  # (half/2,)
        self.register_buffer("inv_freq", inv_freq, persistent=False)

    def forward(self, pos: torch.Tensor) -> Rope:
        angles = pos[..., None].float() * self.inv_freq  # (..., N, 2, half/2)
        angles = torch.cat((angles, angles), dim=-1)  # (..., N, 2, half): rotate-half layout per axis
        angles = angles.flatten(-2)  # (..., N, head_dim): y channels then x channels
        return angles.cos().unsqueeze(-3), angles.sin().unsqueeze(-3)


# ----------------------------------------------------------------------------- position helpers

def grid_positions(h: int, w: int, device=None) -> torch.Tensor:
    """(h * w, 2) float (y, x) of the patch grid in row-major token order."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([ys, xs], dim=-1).reshape(-1, 2).float()


def positions_to_uv(pos: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(..., 2) (y, x) patch positions -> (..., 2) image coordinates (u, v) in [0, 1] (patch centres)."""
    return torch.stack([(pos[..., 1] + 0.5) / w, (pos[..., 0] + 0.5) / h], dim=-1)


def uv_to_positions(uv: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(..., 2) image coordinates (u, v) in [0, 1] -> (..., 2) continuous (y, x) patch positions."""
    return torch.stack([uv[..., 1] * h - 0.5, uv[..., 0] * w - 0.5], dim=-1)
