"""VGG19 perceptual term of the reconstruction loss, from a local weights file only.

Pretrained weights cannot be downloaded on this project's machines (and torchvision is not
installable beside this torch), so the VGG19 feature stack is built here and loaded from the
state dict named by `loss.vgg_weights`, with torchvision's key names (`features.<i>.weight`,
`features.<i>.bias`; `classifier.*` keys are ignored). Without a file the term is off and
`build_perceptual` logs that. The weights are non-persistent buffers: frozen, moved by `.to()`,
and never written into model checkpoints.

Loss: sum over layers relu1_2, relu2_2, relu3_4, relu4_4, relu5_4 of the mean squared feature
difference, on ImageNet-normalised images.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .backbone import IMAGENET_MEAN, IMAGENET_STD
from .config import LossConfig

log = logging.getLogger(__name__)

# torchvision vgg19 `features`: channels per conv, "M" = 2x2 max-pool.
VGG19_LAYOUT = (64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512)
TAPS = (3, 8, 17, 26, 35)  # `features` indices of relu1_2, relu2_2, relu3_4, relu4_4, relu5_4


def _conv_indices() -> list[tuple[int, int, int]]:
    """(features index, in channels, out channels) of every conv in VGG19_LAYOUT."""
    convs, idx, ch = [], 0, 3
    for item in VGG19_LAYOUT:
        if item == "M":
            idx += 1
            continue
        convs.append((idx, ch, item))
        idx, ch = idx + 2, item  # conv, relu
    return convs


class VGG19Perceptual(nn.Module):
    def __init__(self, state: dict[str, torch.Tensor]):
        super().__init__()
        self.convs = _conv_indices()
        for idx, cin, cout in self.convs:
            w, b = state[f"features.{idx}.weight"], state[f"features.{idx}.bias"]
            self.register_buffer(f"w{idx}", w.float().clone(), persistent=False)
            self.register_buffer(f"b{idx}", b.float().clone(), persistent=False)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def features(self, img: torch.Tensor) -> list[torch.Tensor]:
        """img (B, 3, S, S) in [0, 1] -> activations at TAPS."""
        x, out, idx = (img - self.mean) / self.std, [], 0
        for item in VGG19_LAYOUT:
            if item == "M":
                x, idx = F.max_pool2d(x, 2), idx + 1
                continue
            x = F.relu(F.conv2d(x, getattr(self, f"w{idx}"), getattr(self, f"b{idx}"), padding=1))
            if idx + 1 in TAPS:
                out.append(x)
            idx += 2
        return out

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Perceptual distance of (B, 3, S, S) images in [0, 1] (target is not differentiated)."""
        with torch.no_grad():
            ref = self.features(target)
        return sum(F.mse_loss(p, r) for p, r in zip(self.features(pred), ref))


def check_vgg_state(state: dict[str, torch.Tensor], path: str) -> None:
    """Raise ValueError naming the missing or mis-shaped VGG19 keys of `state`."""
    missing, bad = [], []
    for idx, cin, cout in _conv_indices():
        for name, shape in ((f"features.{idx}.weight", (cout, cin, 3, 3)), (f"features.{idx}.bias", (cout,))):
            if name not in state:
                missing.append(name)
            elif tuple(state[name].shape) != shape:
                bad.append(f"{name}: file {tuple(state[name].shape)} vs VGG19 {shape}")
    if missing or bad:
        raise ValueError(f"loss.vgg_weights={path!r} is not a VGG19 state dict (torchvision names):\n"
                         f"  missing keys: {missing}\n  mis-shaped keys: {bad}")


def build_perceptual(cfg: LossConfig) -> Optional[VGG19Perceptual]:
    """The perceptual module when loss.vgg_weights is set and weighted, else None (logged)."""
    if cfg.vgg_weights is None or cfg.rec_perceptual_weight == 0:
        log.info("perceptual loss off: %s", "loss.vgg_weights not set" if cfg.vgg_weights is None
                 else "loss.rec_perceptual_weight = 0")
        return None
    if not Path(cfg.vgg_weights).is_file():
        raise FileNotFoundError(f"loss.vgg_weights={cfg.vgg_weights!r}: no such file")
    state = torch.load(cfg.vgg_weights, map_location="cpu", weights_only=True)
    check_vgg_state(state, cfg.vgg_weights)
    log.info("perceptual loss on: VGG19 weights from %s", cfg.vgg_weights)
    return VGG19Perceptual(state)
