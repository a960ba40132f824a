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

Rope = tuple[torch.Tensor, torch.Tensor]  # (cos, sin with the rotate-half sign: apply_rope), each (..., 1, N, head_dim)


def apply_rope(x: torch.Tensor, rope: Rope) -> torch.Tensor:
    """Rotate x (B, nh, N, hs) by the angles of its positions; rope from RoPE2D.forward.

    Per axis half [a, b] the rotate-half form is [a, b] cos + [-b, a] sin. The two quarters are
    swapped in one flip and the sign lives in RoPE2D's sin, so a call is four tensor ops, not ten
    (chunk, negate and concatenate twice): these attentions run on 16 tokens, where op count is the cost."""
    cos, signed_sin = rope
    swapped = x.unflatten(-1, (2, 2, x.shape[-1] // 4)).flip(-2).flatten(-3)  # [a_y, b_y, a_x, b_x] -> [b_y, a_y, b_x, a_x]
    return x * cos + swapped * signed_sin


class RoPE2D(nn.Module):
    """Positions (..., N, 2) as (y, x), continuous allowed -> (cos, signed sin), each (..., 1, N, head_dim)."""

    def __init__(self, head_dim: int, base: float = 100.0):
        super().__init__()
        if head_dim % 4:
            raise ValueError(f"RoPE2D: head_dim={head_dim} must be divisible by 4")
        half = head_dim // 2  # channels per axis
        inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, dtype=torch.float32) / half))  # (half/2,)
        self.register_buffer("inv_freq", inv_freq, persistent=False)
        quarter = torch.ones(half // 2)
        self.register_buffer("quarter_sign", torch.cat([-quarter, quarter, -quarter, quarter]), persistent=False)

    def forward(self, pos: torch.Tensor) -> Rope:
        angles = pos[..., None].float() * self.inv_freq  # (..., N, 2, half/2)
        angles = torch.cat((angles, angles), dim=-1)  # (..., N, 2, half): rotate-half layout per axis
        angles = angles.flatten(-2)  # (..., N, head_dim): y channels then x channels
        sign = self.quarter_sign.to(angles.dtype)  # (head_dim,) -1 on each half's first quarter
        return angles.cos().unsqueeze(-3), (angles.sin() * sign).unsqueeze(-3)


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
