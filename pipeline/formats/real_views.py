"""One annotated photo of a real dataset (LINEMOD, CO3D) in the project's conventions, and the
seeded draw of its pairs."""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.seeds import stable_int

log = logging.getLogger("pipeline.evaluation.real")


class RealDataError(ValueError):
    """A real-image dataset that cannot be scored; the message names the file or setting."""


@dataclass(frozen=True)
class RealView:
    """One annotated photo of one object, in the project's conventions."""

    unit: str              # what pairs are drawn within: the LINEMOD object, the CO3D sequence
    group: str             # the per-group rows: object (LINEMOD) or category (CO3D)
    rgb_path: Path
    mask_path: Path
    K: np.ndarray          # (3, 3) pixels, this photo's
    R: np.ndarray          # (3, 3) world-to-camera, OpenCV axes
    cam_pos: np.ndarray    # (3,) camera centre in world units (stored, not used for scoring)


def unit_rng(seed: int, name: str, unit: str) -> np.random.Generator:
    """The draw of one object's or sequence's pairs depends on (seed, dataset, unit) only."""
    return np.random.default_rng([seed, stable_int(f"real/{name}"), stable_int(unit)])
