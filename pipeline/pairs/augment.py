"""Perturbations of a view: in-plane turn and pasted background, drawn from seeds.

One :class:`Perturbation` per image of a pair. Test and val pairs carry theirs in the
shard (drawn by pack from ``pack.seed``); training pairs draw fresh ones every epoch from
(seed, epoch, index) in the loader. A background is stored as (kind, seed), not as
pixels: :func:`make_background` regenerates the same pixels at any output size, so the
shard stays small and the perturbation stays fixed.

Background kinds: random colour, two-colour (bilinear) gradient, smooth noise texture,
or, in test and val when ``pack.background_dir`` is given, a random crop of one of the
user's images instead (training keeps the synthetic kinds, so those images stay unseen).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence

import cv2
import numpy as np

NONE, COLOUR, GRADIENT, NOISE, IMAGE = 0, 1, 2, 3, 4
KIND_NAMES = {NONE: "none", COLOUR: "colour", GRADIENT: "gradient", NOISE: "noise", IMAGE: "image"}
SYNTHETIC_KINDS = (COLOUR, GRADIENT, NOISE)
SEED_MAX = 2**62


@dataclass(frozen=True)
class Perturbation:
    """What is done to one image: turn counter-clockwise by ``theta_deg``, paste background (kind, seed).

    ``residual_deg``: a further turn after the canonical turn (training only): the canonical turn
    removes the in-plane rotation an image was given, so without it the model never sees the
    in-plane residuals that the canonical turn leaves on pairs whose shading disagrees.
    """

    theta_deg: float = 0.0
    bg_kind: int = NONE
    bg_seed: int = 0
    residual_deg: float = 0.0


def draw_perturbation(rng: np.random.Generator, inplane_p: float, background_p: float,
                      kinds: Sequence[int]) -> Perturbation:
    """Turn with probability ``inplane_p`` (theta ~ U[-180, 180]), background with ``background_p``.

    Always consumes the same number of draws, so one image's choice never shifts the next one's.
    """
    turn, paste, theta, kind, seed = rng.random(), rng.random(), rng.uniform(-180.0, 180.0), \
        rng.integers(len(kinds)), rng.integers(SEED_MAX)
    return Perturbation(theta_deg=float(theta) if turn < inplane_p else 0.0,
                        bg_kind=int(kinds[kind]) if paste < background_p else NONE,
                        bg_seed=int(seed))


def with_residual_turn(rng: np.random.Generator, perturbation: Perturbation, p: float,
                       max_deg: float) -> Perturbation:
    """``perturbation`` with a residual turn U[-max_deg, max_deg] with probability ``p``; 2 draws always."""
    take, angle = rng.random(), rng.uniform(-max_deg, max_deg)
    return replace(perturbation, residual_deg=float(angle)) if take < p else perturbation


def make_background(kind: int, seed: int, size: int, images: Sequence[np.ndarray] = ()) -> np.ndarray | None:
    """(size, size, 3) uint8 background of ``kind`` from ``seed``; None for kind NONE.

    ``images`` are the decoded user backgrounds (H, W, 3) uint8 that kind IMAGE crops from.
    Everything is drawn small and resized, so a background costs a few microseconds.
    """
    if kind == NONE:
        return None
    rng = np.random.default_rng(seed)
    if kind == COLOUR:
        colour = rng.integers(0, 256, (1, 1, 3), dtype=np.uint8)
        return cv2.resize(colour, (size, size), interpolation=cv2.INTER_NEAREST)
    if kind == GRADIENT:
        corners = rng.integers(0, 256, (2, 2, 3), dtype=np.uint8)  # bilinear between 4 colours
        return cv2.resize(corners, (size, size), interpolation=cv2.INTER_LINEAR)
    if kind == NOISE:  # smooth blobs of 4..32 cells plus a fine grain of 4 px cells
        cells = int(rng.integers(4, 33))
        coarse = cv2.resize(rng.integers(0, 256, (cells, cells, 3), dtype=np.uint8), (size, size),
                            interpolation=cv2.INTER_CUBIC)
        grain = cv2.resize(rng.integers(0, 256, (max(size // 4, 1),) * 2 + (3,), dtype=np.uint8), (size, size),
                           interpolation=cv2.INTER_NEAREST)
        return cv2.addWeighted(coarse, 0.85, grain, 0.15, 0.0)
    if kind == IMAGE:
        if not images:
            raise ValueError("make_background: kind 'image' needs background images (pack.background_dir)")
        image = images[int(rng.integers(len(images)))]
        h, w = image.shape[:2]
        side = int(min(h, w) * rng.uniform(0.5, 1.0))
        y, x = int(rng.integers(h - side + 1)), int(rng.integers(w - side + 1))
        crop = image[y:y + side, x:x + side]
        if rng.random() < 0.5:
            crop = crop[:, ::-1]
        return cv2.resize(np.ascontiguousarray(crop), (size, size), interpolation=cv2.INTER_AREA)
    raise ValueError(f"make_background: unknown kind {kind} (known: {KIND_NAMES})")
