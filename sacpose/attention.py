"""Transformer building blocks: RoPE self-attention, RoPE cross-attention, MLP and pre-norm blocks.

Parameter names follow CroCo (`qkv`, `proj`, `projq/projk/projv`, `norm1`, `mlp.fc1`, ...) so the
backbone loads CroCo checkpoints by name. `rope` arguments are (cos, sin) pairs from
`sacpose.rope.RoPE2D`, computed once per forward by the owning module.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .rope import Rope, apply_rope


def layer_norm(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, eps=1e-6)


def _split_heads(x: torch.Tensor, nh: int) -> torch.Tensor:
    B, N, C = x.shape
    return x.view(B, N, nh, C // nh).transpose(1, 2)  # (B, nh, N, hs)


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    B, nh, N, hs = x.shape
    return x.transpose(1, 2).reshape(B, N, nh * hs)  # (B, N, C)


class Attention(nn.Module):
    """Multi-head self-attention with optional RoPE on queries and keys."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: Optional[Rope] = None) -> torch.Tensor:
        B, N, C = x.shape
        qkv = self.qkv(x).view(B, N, 3, self.num_heads, C // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4).unbind(0)  # (B, nh, N, hs) each
        if rope is not None:
            q, k = apply_rope(q, rope), apply_rope(k, rope)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, nh, N, hs)
        return self.proj(_merge_heads(y))  # (B, N, C)


class CrossAttention(nn.Module):
    """Multi-head cross-attention: x (B, N, C) attends to ctx (B, M, C); RoPE on each side's positions."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True):
        super().__init__()
        self.num_heads = num_heads
        self.projq = nn.Linear(dim, dim, bias=qkv_bias)
        self.projk = nn.Linear(dim, dim, bias=qkv_bias)
        self.projv = nn.Linear(dim, dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor,
                rope_x: Optional[Rope] = None, rope_ctx: Optional[Rope] = None) -> torch.Tensor:
        q = _split_heads(self.projq(x), self.num_heads)  # (B, nh, N, hs)
        k = _split_heads(self.projk(ctx), self.num_heads)  # (B, nh, M, hs)
        v = _split_heads(self.projv(ctx), self.num_heads)  # (B, nh, M, hs)
        if rope_x is not None:
            q = apply_rope(q, rope_x)
        if rope_ctx is not None:
            k = apply_rope(k, rope_ctx)
        y = F.scaled_dot_product_attention(q, k, v)  # (B, nh, N, hs)
        return self.proj(_merge_heads(y))  # (B, N, C)


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: Optional[int] = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """ViT block: x = x + MHSA(LN(x)); x = x + MLP(LN(x))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = layer_norm(dim)
        self.attn = Attention(dim, num_heads)
        self.norm2 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: torch.Tensor, rope: Optional[Rope] = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), rope)
        return x + self.mlp(self.norm2(x))


class CrossBlock(nn.Module):
    """x = x + MHSA(LN(x)); x = x + MHCA(LN(x), LN(ctx)); x = x + MLP(LN(x)).

    Either attention can be switched off (the correspondence ablations 'w/o Self' and 'w/o Cross');
    a switched-off sublayer is not built, so it has no parameters. ``cross_rope=False`` leaves
    RoPE out of the cross-attention (positions of two different images: only a prior on where a
    match lies), keeping it in the self-attention.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0,
                 self_attention: bool = True, cross_attention: bool = True, cross_rope: bool = True):
        super().__init__()
        self.cross_rope = cross_rope
        if self_attention:
            self.norm1 = layer_norm(dim)
            self.attn = Attention(dim, num_heads)
        if cross_attention:
            self.norm2 = layer_norm(dim)
            self.norm_y = layer_norm(dim)
            self.cross_attn = CrossAttention(dim, num_heads)
        self.norm3 = layer_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.self_attention, self.cross_attention = self_attention, cross_attention

    def forward(self, x: torch.Tensor, ctx: torch.Tensor,
                rope_x: Optional[Rope] = None, rope_ctx: Optional[Rope] = None) -> torch.Tensor:
        if self.self_attention:
            x = x + self.attn(self.norm1(x), rope_x)
        if self.cross_attention:
            ropes = (rope_x, rope_ctx) if self.cross_rope else (None, None)
            x = x + self.cross_attn(self.norm2(x), self.norm_y(ctx), *ropes)
        return x + self.mlp(self.norm3(x))
