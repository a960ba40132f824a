"""A confidence that predicts the error: the agreement of the model's test-time answers, calibrated.

The model answers each pair several times (as given, swapped, mirrored: ``model.test_time_views``).
Where the answers agree the pair is usually easy; where they scatter the images are ambiguous to the
model (a symmetric object, a view that hides what the other shows). The spread (mean angle of the
answers to their chordal mean, degrees) becomes P(error < threshold) by a logistic fit on
validation pairs at the end of training, stored in the model file: ``sigmoid(a + b log(1 + spread))``.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from sacpose.geometry import angular_error_deg


def answer_spread_deg(answers: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """(V, B, 3, 3) answers and (B, 3, 3) their mean -> (B,) mean angle (deg) of the answers to the mean."""
    V = answers.shape[0]
    return angular_error_deg(mean.expand(V, *mean.shape).reshape(-1, 3, 3), answers.reshape(-1, 3, 3)).reshape(V, -1).mean(0)


@dataclass(frozen=True)
class Calibration:
    """P(error < threshold_deg) = sigmoid(a + b log(1 + spread_deg)), fitted on ``pairs`` validation pairs."""

    a: float
    b: float
    threshold_deg: float
    pairs: int

    def probability(self, spread_deg: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-(self.a + self.b * np.log1p(np.asarray(spread_deg, dtype=np.float64)))))

    def to_dict(self) -> dict:
        return asdict(self)


def fit_calibration(spread_deg: np.ndarray, error_deg: np.ndarray, threshold_deg: float = 30.0,
                    iterations: int = 50, ridge: float = 1e-3) -> Calibration:
    """Logistic regression of (error < threshold) on log(1 + spread) by Newton's method (two parameters)."""
    x = np.log1p(np.asarray(spread_deg, dtype=np.float64))
    y = (np.asarray(error_deg) < threshold_deg).astype(np.float64)
    if len(x) == 0:
        raise ValueError("fit_calibration: no pairs")
    X = np.stack([np.ones_like(x), x], axis=1)  # (P, 2)
    w = np.zeros(2)
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-X @ w))
        gradient = X.T @ (p - y) + ridge * w
        hessian = (X * (p * (1 - p))[:, None]).T @ X + ridge * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return Calibration(float(w[0]), float(w[1]), float(threshold_deg), int(len(x)))


def auroc(scores: np.ndarray, positive: np.ndarray) -> float | None:
    """Area under the ROC curve of ``scores`` for the boolean ``positive`` (ties count half); None if one class."""
    scores, positive = np.asarray(scores, dtype=np.float64), np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    # Mann-Whitney U, counted: each positive scores above how many negatives, and ties with how many.
    # Integer counts, so U is exact and the area the same bits as from rank sums.
    negatives = np.sort(scores[~positive])
    below = np.searchsorted(negatives, scores[positive], side="left")
    tied = np.searchsorted(negatives, scores[positive], side="right") - below
    return float((int(below.sum()) + 0.5 * int(tied.sum())) / (n_pos * n_neg))


def reliability(probability: np.ndarray, correct: np.ndarray, bins: int = 10) -> list[dict]:
    """Per bin of predicted probability: its mean prediction, the observed rate and the pair count."""
    probability, correct = np.asarray(probability, dtype=np.float64), np.asarray(correct, dtype=bool)
    edges = np.linspace(0, 1, bins + 1)
    which = np.clip(np.digitize(probability, edges) - 1, 0, bins - 1)
    return [{"bin": f"{edges[b]:.1f}-{edges[b + 1]:.1f}", "predicted": float(probability[which == b].mean()),
             "observed": float(correct[which == b].mean()), "pairs": int((which == b).sum())}
            for b in range(bins) if (which == b).any()]
