"""Benchmark metrics of relative rotation: mAE, median, Acc@k, per category and per angle bin.

All functions take per-pair angular errors in degrees (see ``geometry.angular_error_deg``)
as NumPy arrays; they are plain arithmetic so they can be checked on hand-made rotations.
"""
from __future__ import annotations

from collections import defaultdict
from typing import Sequence

import numpy as np


def accuracy_key(threshold_deg: float) -> str:
    """The summary key of Acc@k: ``acc15`` for 15, ``acc7p5`` for 7.5 (distinct for every threshold)."""
    return "acc" + f"{float(threshold_deg):g}".replace(".", "p")


def number_label(value: float) -> str:
    """A bin edge as text: ``15`` for 15.0, ``7.5`` for 7.5."""
    return f"{float(value):g}"


def summarise_errors(errors_deg: np.ndarray, thresholds_deg: Sequence[float] = (15.0, 30.0)) -> dict:
    """``{"pairs", "mae_deg", "median_deg", "acc15", "acc30", ...}`` for one set of pairs.

    Acc@k counts errors strictly below k degrees, as a fraction in [0, 1] (key: :func:`accuracy_key`).
    """
    errors = np.asarray(errors_deg, dtype=np.float64)
    if errors.ndim != 1:
        raise ValueError(f"errors_deg must be 1-D, got shape {errors.shape}")
    if len(errors) == 0:
        return {"pairs": 0, "mae_deg": None, "median_deg": None,
                **{accuracy_key(t): None for t in thresholds_deg}}
    summary = {"pairs": int(len(errors)), "mae_deg": float(errors.mean()), "median_deg": float(np.median(errors))}
    for threshold in thresholds_deg:
        summary[accuracy_key(threshold)] = float((errors < threshold).mean())
    return summary


def per_group(errors_deg: np.ndarray, groups: Sequence[str], thresholds_deg=(15.0, 30.0)) -> dict:
    """The summary of each group (e.g. category), keyed by group name, sorted."""
    members = defaultdict(list)
    for error, group in zip(np.asarray(errors_deg, dtype=np.float64), groups):
        members[group].append(error)
    return {g: summarise_errors(np.asarray(members[g]), thresholds_deg) for g in sorted(members)}


def per_angle_bin(errors_deg: np.ndarray, gt_angles_deg: np.ndarray, bin_deg: float = 15.0,
                  thresholds_deg=(15.0, 30.0)) -> dict:
    """Summaries per ground-truth relative angle bin, keyed ``"0-15"``, ``"15-30"``, ... (``"0-7.5"`` ...)."""
    gt = np.asarray(gt_angles_deg, dtype=np.float64)
    bins = np.floor(gt / bin_deg).astype(int)
    labels = [f"{number_label(b * bin_deg)}-{number_label((b + 1) * bin_deg)}" for b in bins]
    grouped = per_group(errors_deg, labels, thresholds_deg)
    return dict(sorted(grouped.items(), key=lambda kv: float(kv[0].split("-")[0])))


def accuracy_curve(errors_deg: np.ndarray, max_deg: int = 180, step_deg: int = 1) -> list[dict]:
    """Fraction of pairs with error below each threshold from 0 to ``max_deg`` (for plots)."""
    errors = np.sort(np.asarray(errors_deg, dtype=np.float64))
    thresholds = np.arange(0, max_deg + step_deg, step_deg)
    below = np.searchsorted(errors, thresholds, side="left") / max(len(errors), 1)
    return [{"threshold_deg": int(t), "accuracy": float(a)} for t, a in zip(thresholds, below)]
