"""Feature extractor: a ViT with patch size 16 and 2D RoPE, CroCo v2 compatible (paper sec. 3.2).

Images come in as RGB in [0, 1]; ImageNet normalisation happens inside. Parameter names equal
CroCo's encoder (`patch_embed.proj`, `enc_blocks.<i>.*`, `enc_norm`), so `load_croco_weights`
loads the encoder of a CroCo checkpoint by name (its decoder keys are ignored) and raises a
ValueError naming every missing, unexpected or mis-shaped key when the file does not fit.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import torch
import torch.nn as nn

from .attention import Block, layer_norm
from .config import ModelConfig
from .rope import RoPE2D, grid_positions

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# CroCo pre-training parts that are not the encoder: present in its checkpoints, not used here.
CROCO_DECODER_PREFIXES = ("decoder_embed.", "dec_blocks.", "dec_norm.", "mask_token", "prediction_head.")


class PatchEmbed(nn.Module):
    """(B, 3 or 4, S, S) -> (B, N, C) with N = (S / p)^2 tokens in row-major order."""

    def __init__(self, patch_size: int, dim: int, in_channels: int = 3):
        super().__init__()
        self.proj = nn.Conv2d(in_channels, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, img: torch.Tensor, stem_side: int = 0) -> tuple[torch.Tensor, None]:
        return self.proj(img).flatten(2).transpose(1, 2), None  # (B, N, C); no finer map


class ConvPatchEmbed(nn.Module):
    """(B, 3 or 4, S, S) -> (B, N, C): log2(p) stride-2 3x3 conv stages, then a 1x1 projection.

    The convolutional stem of Xiao et al. 2021 ("Early convolutions help transformers see
    better"): a ViT trained from scratch on little data optimises far better with it than with
    one linear p x p patch projection. Widths double from C / 2^(stages - 1) up to C.
    """

    def __init__(self, patch_size: int, dim: int, in_channels: int = 3):
        super().__init__()
        stages = patch_size.bit_length() - 1  # patch_size is a power of two
        widths = [max(dim >> (stages - 1 - i), 16) for i in range(stages)]
        layers, width_in = [], in_channels
        for width in widths:
            layers += [nn.Conv2d(width_in, width, 3, stride=2, padding=1, bias=False),
                       nn.GroupNorm(1, width), nn.GELU()]
            width_in = width
        self.stem = nn.Sequential(*layers)
        self.proj = nn.Conv2d(width_in, dim, 1)

        self.widths = widths

    def forward(self, img: torch.Tensor, stem_side: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
        """-> tokens (B, N, C) and the stem's map (B, Cs, stem_side, stem_side) (None for stem_side 0)."""
        x, stem_map = img, None
        for layer in self.stem:
            x = layer(x)
            if x.shape[-1] == stem_side:
                stem_map = x  # ends as the last layer's output at that size: the stage's
        return self.proj(x).flatten(2).transpose(1, 2), stem_map


class ViTBackbone(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.image_size, self.grid = cfg.image_size, cfg.grid_size
        self.in_channels = 4 if cfg.mask_input else 3
        self.patch_embed = (ConvPatchEmbed(cfg.patch_size, cfg.embed_dim, self.in_channels) if cfg.patch_embed == "conv"
                            else PatchEmbed(cfg.patch_size, cfg.embed_dim, self.in_channels))
        self.enc_blocks = nn.ModuleList(
            [Block(cfg.embed_dim, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.enc_norm = layer_norm(cfg.embed_dim)
        self.rope = RoPE2D(cfg.embed_dim // cfg.num_heads, cfg.rope_base)
        self.register_buffer("pos", grid_positions(self.grid, self.grid), persistent=False)  # (N, 2) (y, x)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def stem_width(self, size: int) -> int:
        """Channels of the conv stem's map at size x size."""
        return self.patch_embed.widths[(self.image_size // size).bit_length() - 2]

    def forward(self, img: torch.Tensor, stem_side: int = 0) -> tuple[torch.Tensor, torch.Tensor | None]:
        """img (B, 3, S, S) RGB in [0, 1] (model.mask_input: (B, 4, S, S), the mask last) -> features (B, N, C)
        and the conv stem's map at side
        ``stem_side`` (B, Cs, stem_side, stem_side) (model.match_grid; None for 0 or a linear embedding)."""
        if img.shape[-3:] != (self.in_channels, self.image_size, self.image_size):
            raise ValueError(f"backbone expects (B, {self.in_channels}, {self.image_size}, {self.image_size}) images, "
                             f"got {tuple(img.shape)}")
        rgb = (img[:, :3] - self.mean) / self.std
        img = torch.cat([rgb, 2 * img[:, 3:] - 1], dim=1) if self.in_channels == 4 else rgb  # mask {0, 1} -> {-1, 1}
        x, stem_map = self.patch_embed(img, stem_side)  # (B, N, C)
        rope = self.rope(self.pos)  # once per forward, shared by every block
        for blk in self.enc_blocks:
            x = blk(x, rope)
        return self.enc_norm(x), stem_map  # (B, N, C)


def _read_state_dict(path: str) -> dict[str, torch.Tensor]:
    """A checkpoint's tensors: a raw state dict or one under 'model' / 'state_dict' (CroCo: 'model')."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"model.backbone_weights={path!r}: no such file")
    # weights_only loading; CroCo checkpoints also pickle their argparse.Namespace of arguments.
    with torch.serialization.safe_globals([argparse.Namespace]):
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):
        if isinstance(ckpt, dict) and isinstance(ckpt.get(key), dict):
            ckpt = ckpt[key]
    if not isinstance(ckpt, dict):
        raise ValueError(f"model.backbone_weights={path!r}: expected a state dict, got {type(ckpt).__name__}")
    return {k.removeprefix("module."): v for k, v in ckpt.items() if isinstance(v, torch.Tensor)}


def _names(keys: list[str], limit: int = 20) -> str:
    more = f" ... (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def load_croco_weights(backbone: ViTBackbone, path: str) -> None:
    """Load a CroCo (v2, RoPE) checkpoint's encoder into `backbone`; raise ValueError if it does not fit."""
    state = {k: v for k, v in _read_state_dict(path).items() if not k.startswith(CROCO_DECODER_PREFIXES)}
    own = backbone.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    mis_shaped = sorted(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                        for k in set(own) & set(state) if state[k].shape != own[k].shape)
    if missing or unexpected or mis_shaped:
        raise ValueError(
            f"model.backbone_weights={path!r} does not fit the backbone "
            f"(embed_dim/depth/num_heads/patch_size must match the checkpoint):\n"
            f"  missing keys ({len(missing)}): {_names(missing)}\n"
            f"  unexpected keys ({len(unexpected)}): {_names(unexpected)}\n"
            f"  mis-shaped keys ({len(mis_shaped)}): {_names(mis_shaped)}")
    backbone.load_state_dict(state, strict=True)
    log.info("backbone: loaded %d CroCo tensors from %s", len(state), path)
