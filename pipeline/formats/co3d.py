"""CO3D v2: a reader of its annotations with PyTorch3D's camera convention converted.

(The fixture writer is ``pipeline.formats.real_export``.)

Layout::

    <root>/<category>/frame_annotations.jgz      gzip JSON list, one entry per frame
                     /sequence_annotations.jgz   gzip JSON list, one entry per sequence
                     /<sequence>/images/frameNNNNNN.jpg, masks/frameNNNNNN.png   (paths relative to <root>)

A frame's ``viewpoint`` is a PyTorch3D camera: row vectors, ``X_view = X_world @ R + T``,
view axes x left, y up, z forward, and ``focal_length`` / ``principal_point`` in NDC
(``intrinsics_format``: ``ndc_isotropic`` in v2, where the shorter image side spans [-1, 1]
and +x, +y point left and up; ``ndc_norm_image_bounds`` in v1, each side spanning [-1, 1]).
The project's camera (OpenCV, column vectors ``x = R x_world + t``, x right, y down) is

    R_cv = diag(-1, -1, 1) @ R_p3d^T      t_cv = diag(-1, -1, 1) @ T_p3d
    f_px = f_ndc * s      c_px = (W/2, H/2) - p_ndc * s      s = min(H, W)/2 (isotropic)

which is PyTorch3D's own ``opencv_from_cameras_projection``; its image centre (W/2, H/2) is
this project's continuous-pixel convention too. :func:`pytorch3d_from_opencv` is the inverse,
used by the fixture writer (``pipeline.formats.real_export``), and ``tests/test_co3d.py`` checks the round trip on renders.
"""
from __future__ import annotations

import gzip
import json
import logging
from collections import Counter, defaultdict
from pathlib import Path
from typing import Sequence

import numpy as np

from pipeline.formats.real_views import RealDataError, RealView, unit_rng

log = logging.getLogger("pipeline.formats.co3d")
P3D_TO_CV = np.diag([-1.0, -1.0, 1.0])  # PyTorch3D view axes (x left, y up) -> OpenCV (x right, y down)
FORMATS = ("ndc_isotropic", "ndc_norm_image_bounds")
MIN_ABS_DET_K = 1e-9


def ndc_scale(image_hw: Sequence[int], intrinsics_format: str) -> np.ndarray:
    """(sx, sy): pixels per NDC unit along x and y."""
    h, w = (float(v) for v in image_hw)
    if intrinsics_format == "ndc_isotropic":
        return np.array([min(h, w) / 2, min(h, w) / 2])
    if intrinsics_format == "ndc_norm_image_bounds":
        return np.array([w / 2, h / 2])
    raise ValueError(f"intrinsics_format {intrinsics_format!r} is not one of {', '.join(FORMATS)}")


def opencv_from_pytorch3d(R: np.ndarray, T: np.ndarray, focal: Sequence[float], principal: Sequence[float],
                          image_hw: Sequence[int], intrinsics_format: str = "ndc_isotropic"
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(R_cv (3, 3) world-to-camera, t_cv (3,), K (3, 3) pixels) of one PyTorch3D camera."""
    R, T = np.asarray(R, dtype=np.float64).reshape(3, 3), np.asarray(T, dtype=np.float64).reshape(3)
    scale = ndc_scale(image_hw, intrinsics_format)
    h, w = (float(v) for v in image_hw)
    f = np.asarray(focal, dtype=np.float64).reshape(2) * scale
    c = np.array([w / 2, h / 2]) - np.asarray(principal, dtype=np.float64).reshape(2) * scale
    K = np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])
    return P3D_TO_CV @ R.T, P3D_TO_CV @ T, K


def pytorch3d_from_opencv(R: np.ndarray, t: np.ndarray, K: np.ndarray, image_hw: Sequence[int]
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R_p3d, T_p3d, focal_ndc (2,), principal_ndc (2,)) in ``ndc_isotropic``: the inverse of the above."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-12:
        raise ValueError("pytorch3d_from_opencv: PyTorch3D's NDC cameras have no skew")
    scale = ndc_scale(image_hw, "ndc_isotropic")
    h, w = (float(v) for v in image_hw)
    focal = np.array([K[0, 0], K[1, 1]]) / scale
    principal = (np.array([w / 2, h / 2]) - K[:2, 2]) / scale
    return (P3D_TO_CV @ np.asarray(R, dtype=np.float64)).T, P3D_TO_CV @ np.asarray(t, dtype=np.float64), focal, principal


def load_jgz(path: Path) -> list:
    if not path.is_file():
        raise RealDataError(f"{path}: missing (each CO3D category folder holds frame_annotations.jgz and "
                            "sequence_annotations.jgz)")
    try:
        with gzip.open(path, "rt") as handle:
            data = json.load(handle)
    except (OSError, json.JSONDecodeError, EOFError) as err:
        raise RealDataError(f"{path}: not gzip-compressed JSON: {err}") from None
    if not isinstance(data, list):
        raise RealDataError(f"{path}: expected a list of annotations, got {type(data).__name__}")
    return data


def frame_view(frame: dict, root: Path, category: str, source: Path) -> RealView:
    """One frame annotation as a view; a malformed camera is a RealDataError naming ``source``."""
    where = f"{source}: sequence {frame.get('sequence_name')!r} frame {frame.get('frame_number')}"
    try:
        vp, size = frame["viewpoint"], frame["image"]["size"]
        R, t, K = opencv_from_pytorch3d(vp["R"], vp["T"], vp["focal_length"], vp["principal_point"], size,
                                        vp.get("intrinsics_format", "ndc_norm_image_bounds"))
    except (KeyError, TypeError, ValueError) as err:
        raise RealDataError(f"{where}: unusable viewpoint or image size ({err})") from None
    if not np.all(np.isfinite(K)) or abs(np.linalg.det(K)) < MIN_ABS_DET_K:
        raise RealDataError(f"{where}: focal length {vp['focal_length']} gives a K that is not invertible")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise RealDataError(f"{where}: viewpoint.R is not a rotation")
    U, _, Vt = np.linalg.svd(R)
    return RealView(unit=f"{category}/{frame['sequence_name']}", group=category,
                    rgb_path=root / frame["image"]["path"], mask_path=root / frame["mask"]["path"],
                    K=K, R=U @ Vt, cam_pos=-R.T @ t)


def read_co3d(root: str | Path, categories: Sequence[str], sequences_per_category: int = 0, seed: int = 0
              ) -> tuple[list[RealView], dict]:
    """The frames of ``categories`` as views, and the counts of what was read and skipped.

    Sequences come from ``sequence_annotations.jgz`` (sorted; ``sequences_per_category`` > 0
    draws that many from (seed, category)). A frame whose image or mask file is missing, or
    whose ``mask.mass`` is 0 (no object pixel), is skipped and counted; a missing category
    folder or annotation file is a RealDataError naming it.
    """
    root = Path(root)
    if not root.is_dir():
        raise RealDataError(f"{root}: no such folder (co3d.root must hold <category>/frame_annotations.jgz)")
    views, skipped, sequences = [], Counter(), 0
    for category in categories:
        folder = root / category
        if not folder.is_dir():
            raise RealDataError(f"{folder}: category {category!r} not found under co3d.root")
        names = sorted({s["sequence_name"] for s in load_jgz(folder / "sequence_annotations.jgz")})
        if 0 < sequences_per_category < len(names):
            rng = unit_rng(seed, "co3d/sequences", category)
            names = sorted(rng.choice(names, size=sequences_per_category, replace=False).tolist())
        wanted = set(names)
        frames = defaultdict(list)
        source = folder / "frame_annotations.jgz"
        for frame in load_jgz(source):
            if frame.get("sequence_name") in wanted:
                frames[frame["sequence_name"]].append(frame)
        for name in names:
            for frame in sorted(frames[name], key=lambda f: f["frame_number"]):
                view = frame_view(frame, root, category, source)
                reason = ("missing_image" if not view.rgb_path.is_file() else
                          "missing_mask" if not view.mask_path.is_file() else
                          "empty_mask" if frame["mask"].get("mass", 1) == 0 else None)
                if reason:
                    if not skipped[reason]:
                        log.warning("%s: %s; frame skipped (further such skips are counted)",
                                    view.mask_path if reason != "missing_image" else view.rgb_path, reason)
                    skipped[reason] += 1
                    continue
                views.append(view)
        sequences += len(names)
    if not views:
        raise RealDataError(f"{root}: no usable frame in categories {', '.join(categories)} ({dict(skipped)} skipped)")
    return views, {"sequences": sequences, "frames": len(views), "skipped": dict(sorted(skipped.items()))}
