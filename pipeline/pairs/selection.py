"""Query/reference pair selection for one object's views (docs/protocol.md).

A candidate pair is an *ordered* pair (query q, reference r) of two different views of the
same object whose relative rotation angle is below ``pack.max_pair_angle_deg`` and whose
masks both have at least ``pack.min_mask_px`` pixels. Training keeps
``pack.train_pairs_per_object`` seeded candidates; test and val keep all of them (the
protocol's "all ordered pairs under 90 deg", self-pairs excluded), capped by
``pack.eval_pairs_per_object`` with a seeded draw.

Ground truth: dR = R_ref @ R_query^T maps query-camera coordinates to reference-camera
coordinates; its geodesic angle is the pair's angle.
"""
from __future__ import annotations

import numpy as np
import torch

from pipeline.pairs.augment import Perturbation, draw_perturbation
from pipeline.params import PackConfig
from pipeline.seeds import stable_int
from sacpose.geometry import angular_error_deg


def relative_rotation(R_query: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """dR = R_ref @ R_query^T (..., 3, 3)."""
    return R_ref @ np.swapaxes(R_query, -1, -2)


def candidate_pairs(R: np.ndarray, mask_area: np.ndarray, max_angle_deg: float,
                    min_mask_px: int) -> tuple[np.ndarray, np.ndarray]:
    """All valid ordered pairs of one object's views: (pairs (P, 2) int [query, ref], angles (P,)).

    ``R`` (V, 3, 3) world-to-camera rotations, ``mask_area`` (V,) pixels. Sorted by (query, ref).
    """
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(mask_area) != len(R):
        raise ValueError(f"candidate_pairs: R must be (V, 3, 3) with V mask areas, got {R.shape}, {len(mask_area)}")
    R_t = torch.from_numpy(np.asarray(R, dtype=np.float64))
    angles = angular_error_deg(R_t[:, None], R_t[None, :]).numpy()  # (V, V): [q, r], the angle of R_r R_q^T
    usable = np.asarray(mask_area) >= min_mask_px
    ok = (angles < max_angle_deg) & usable[:, None] & usable[None, :] & ~np.eye(len(R), dtype=bool)
    q, r = np.nonzero(ok)  # row-major: sorted by (query, ref)
    return np.stack([q, r], axis=1), angles[q, r]


def select_pairs(object_id: str, R: np.ndarray, mask_area: np.ndarray, config: PackConfig,
                 train: bool) -> tuple[np.ndarray, np.ndarray]:
    """The packed pairs of one object: (pairs (P, 2), angles (P,)), sorted by (query, ref).

    Seeded by (pack.seed, object_id): the choice for one object never depends on the others.
    """
    pairs, angles = candidate_pairs(R, mask_area, config.max_pair_angle_deg, config.min_mask_px)
    keep = config.train_pairs_per_object if train else config.eval_pairs_per_object
    if len(pairs) > keep:
        stream = stable_int("pairs/train" if train else "pairs/eval")
        rng = np.random.default_rng([config.seed, stable_int(object_id), stream])
        chosen = np.sort(rng.choice(len(pairs), size=keep, replace=False))
        pairs, angles = pairs[chosen], angles[chosen]
    return pairs, angles


def eval_perturbations(object_id: str, n_pairs: int, seed: int,
                       kinds: tuple[int, ...]) -> list[tuple[Perturbation, Perturbation]]:
    """The fixed test/val perturbations of an object's pairs: (query, reference) per pair.

    The reference image is turned in-plane by theta ~ U[-180, 180] (folded into dR by the
    loader); both images get a background of a kind drawn uniformly from ``kinds``. The
    query keeps its camera orientation, so the angle between the images is the camera
    pair's plus the reference's turn, as in the protocol's test set.
    """
    rng = np.random.default_rng([seed, stable_int(object_id), stable_int("pairs/perturbations")])
    out = []
    for _ in range(n_pairs):
        query = draw_perturbation(rng, inplane_p=0.0, background_p=1.0, kinds=kinds)
        ref = draw_perturbation(rng, inplane_p=1.0, background_p=1.0, kinds=kinds)
        out.append((query, ref))
    return out
