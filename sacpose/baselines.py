"""Baselines scored on exactly the pairs the model sees.

- ``identity`` (dR = I, the floor every method must beat) and ``canonical`` are evaluate's own
  (``pipeline.evaluation.scoring``): they need no image.
- ``sift``: OpenCV SIFT, Lowe's ratio test, the essential matrix with RANSAC from the known
  (crop-adjusted) intrinsics and ``recoverPose``. ``recoverPose`` returns R with
  x_2 = R x_1 + t for camera 1 = query and camera 2 = reference, which is dR's convention.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MIN_MATCHES = 8  # the five-point solver needs 5; below 8 RANSAC is a coin toss


@dataclass(frozen=True)
class BaselineResult:
    dR: np.ndarray           # (3, 3) predicted query-to-reference rotation
    matches: int             # inlier-candidate matches after the ratio test
    fallback: bool           # True when too few matches: the pair counts as identity


class SiftBaseline:
    """SIFT + ratio test + essential matrix (RANSAC) + recoverPose, one detector reused."""

    def __init__(self, ratio: float = 0.75, ransac_threshold_px: float = 1.0, seed: int = 0):
        self.sift = cv2.SIFT_create()
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.ratio = ratio
        self.threshold = ransac_threshold_px
        self.seed = seed

    def _features(self, image: np.ndarray, mask: np.ndarray | None):
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        mask8 = None if mask is None else (mask > 0).astype(np.uint8) * 255
        return self.sift.detectAndCompute(gray, mask8)

    def __call__(self, query: np.ndarray, ref: np.ndarray, K_query: np.ndarray, K_ref: np.ndarray,
                 query_mask: np.ndarray | None = None, ref_mask: np.ndarray | None = None) -> BaselineResult:
        """Estimate dR from two uint8 images (H, W, 3) and their intrinsics."""
        kq, dq = self._features(query, query_mask)
        kr, dr = self._features(ref, ref_mask)
        if dq is None or dr is None or len(kq) < 2 or len(kr) < 2:
            return BaselineResult(np.eye(3), 0, True)
        pairs = self.matcher.knnMatch(dq, dr, k=2)
        good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < self.ratio * n.distance]
        if len(good) < MIN_MATCHES:
            return BaselineResult(np.eye(3), len(good), True)
        # Normalised coordinates let one essential-matrix solve use two different intrinsics.
        pq = cv2.undistortPoints(np.float64([kq[m.queryIdx].pt for m in good])[:, None], K_query, None)
        pr = cv2.undistortPoints(np.float64([kr[m.trainIdx].pt for m in good])[:, None], K_ref, None)
        cv2.setRNGSeed(self.seed)  # RANSAC draws from OpenCV's RNG: fix it for reproducible scores
        focal = float(K_query[0, 0] + K_ref[0, 0]) / 2
        E, inliers = cv2.findEssentialMat(pq, pr, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                          threshold=self.threshold / focal)
        if E is None or E.shape[0] < 3:
            return BaselineResult(np.eye(3), len(good), True)
        E = E[:3]  # several solutions come stacked; the first has the most RANSAC support
        _, R, _, _ = cv2.recoverPose(E, pq, pr, np.eye(3), mask=inliers)
        return BaselineResult(R, len(good), False)
