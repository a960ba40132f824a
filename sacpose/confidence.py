"""A confidence that predicts the error: what the model's own answers say about themselves, calibrated.

Three signs of a pair the model gets wrong, each measured at inference at no extra cost:

- ``spread_deg``: the model answers each pair several times (as given, swapped, mirrored:
  ``model.test_time_views``); where the answers scatter, the images are ambiguous to the model (a
  symmetric object, a view that hides what the other shows). Mean angle of the answers to their
  chordal mean, degrees.
- ``fit_residual``: how badly one rotation explains the matched points (the matching head): the
  weighted residual of x^R against dR x^Q, both about their weighted centroids, over the weighted
  extent of x^R. Correspondences that no rotation fits are wrong somewhere (RANSAC's inlier count,
  soft).
- ``match_peak``: how mutual the matches are, the mean over query cells of the largest dual-softmax
  match probability; a view that shows the other's surface from another side matches nothing sharply.

P(error < threshold) = sigmoid(w0 + sum_i w_i feature_i), a logistic fit on the validation pairs at the
end of training, stored in the model file (:class:`Calibration`). The features are the logs of the
first two and the peak itself (``FEATURES``); a model without the matching head calibrates on the
spread alone. Measured on the fam model (docs/probes.md, twenty-fourth stop): AUROC for "error < 30"
on the unseen test pairs 0.78 with the spread alone, 0.81 with the three.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Mapping

import numpy as np
import torch

from sacpose.geometry import angular_error_deg

# feature name -> (the evidence it reads, the transform of that evidence); the order is the fit's
FEATURES = {
    "log_spread": ("spread_deg", np.log1p),
    "log_fit_residual": ("fit_residual", lambda r: np.log(r + 1e-4)),
    "match_peak": ("match_peak", lambda p: p),
}
EVIDENCE = tuple(dict.fromkeys(source for source, _ in FEATURES.values()))  # what estimate() reports


def answer_spread_deg(answers: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """(V, B, 3, 3) answers and (B, 3, 3) their mean -> (B,) mean angle (deg) of the answers to the mean."""
    V = answers.shape[0]
    return angular_error_deg(mean.expand(V, *mean.shape).reshape(-1, 3, 3), answers.reshape(-1, 3, 3)).reshape(V, -1).mean(0)


def match_evidence(points_query: torch.Tensor, points_ref: torch.Tensor, weights: torch.Tensor,
                   dR: torch.Tensor, match_log_prob: torch.Tensor) -> dict[str, torch.Tensor]:
    """A matching head's answer -> its fit residual and match peak, (D,) each.

    points_query, points_ref (D, K, 3) the matched points x^Q, x^R; weights (D, K) their confidences;
    dR (D, 3, 3) the solved rotation; match_log_prob (D, K, K') the dual-softmax log-probabilities.
    """
    w = weights / weights.sum(-1, keepdim=True).clamp_min(1e-9)  # (D, K)
    src = points_query - (w[..., None] * points_query).sum(1, keepdim=True)  # (D, K, 3) about the centroid
    dst = points_ref - (w[..., None] * points_ref).sum(1, keepdim=True)  # (D, K, 3)
    residual = (src @ dR.mT - dst).norm(dim=-1)  # (D, K) |dR x^Q - x^R|
    extent = (w * dst.norm(dim=-1)).sum(-1).clamp_min(1e-6)  # (D,)
    return {"fit_residual": (w * residual).sum(-1) / extent,
            "match_peak": match_log_prob.exp().max(dim=-1).values.mean(-1)}


def feature_matrix(evidence: Mapping[str, np.ndarray], features: tuple[str, ...]) -> np.ndarray:
    """The evidence (each (P,)) -> (P, 1 + F): a column of ones, then each feature."""
    columns = []
    for name in features:
        source, transform = FEATURES[name]
        columns.append(transform(np.asarray(evidence[source], dtype=np.float64)))
    n = len(columns[0]) if columns else 0
    return np.stack([np.ones(n)] + columns, axis=1)


def available_features(evidence: Mapping[str, np.ndarray]) -> tuple[str, ...]:
    """The features whose evidence is present and finite for every pair."""
    def present(source: str) -> bool:
        values = evidence.get(source)
        return values is not None and len(values) > 0 and bool(np.isfinite(np.asarray(values, dtype=np.float64)).all())
    return tuple(name for name, (source, _) in FEATURES.items() if present(source))


@dataclass(frozen=True)
class Calibration:
    """P(error < threshold_deg) = sigmoid(weights . [1, features]), fitted on ``pairs`` validation pairs."""

    features: tuple[str, ...]
    weights: tuple[float, ...]  # bias first, then one per feature
    threshold_deg: float
    pairs: int

    def __post_init__(self):
        unknown = [f for f in self.features if f not in FEATURES]
        if unknown:
            raise ValueError(f"confidence calibration: unknown features {unknown}; known: {list(FEATURES)}")
        if len(self.weights) != len(self.features) + 1:
            raise ValueError(f"confidence calibration: {len(self.weights)} weights for {len(self.features)} features "
                             f"(expected a bias and one per feature)")

    @property
    def evidence(self) -> tuple[str, ...]:
        """The evidence the features read."""
        return tuple(dict.fromkeys(FEATURES[f][0] for f in self.features))

    def probability(self, evidence: Mapping[str, np.ndarray]) -> np.ndarray:
        logit = feature_matrix(evidence, self.features) @ np.asarray(self.weights)
        return 1.0 / (1.0 + np.exp(-logit))

    def to_dict(self) -> dict:
        return {**asdict(self), "features": list(self.features), "weights": list(self.weights)}

    @classmethod
    def from_dict(cls, stored: dict) -> "Calibration":
        """A stored calibration; files before the fit residual and match peak stored the spread's a, b."""
        if "a" in stored:
            return cls(("log_spread",), (float(stored["a"]), float(stored["b"])), float(stored["threshold_deg"]),
                       int(stored["pairs"]))
        return cls(tuple(stored["features"]), tuple(float(w) for w in stored["weights"]), float(stored["threshold_deg"]),
                   int(stored["pairs"]))


def fit_calibration(evidence: Mapping[str, np.ndarray], error_deg: np.ndarray, features: tuple[str, ...] | None = None,
                    threshold_deg: float = 30.0, iterations: int = 100, ridge: float = 1e-3) -> Calibration:
    """Logistic regression of (error < threshold) on the features by Newton's method.

    ``features``: default every feature whose evidence is present and finite (``available_features``).
    The features are standardised for the fit (so the ridge weighs them alike) and the weights folded back.
    """
    features = available_features(evidence) if features is None else tuple(features)
    y = (np.asarray(error_deg) < threshold_deg).astype(np.float64)
    if len(y) == 0:
        raise ValueError("fit_calibration: no pairs")
    X = feature_matrix(evidence, features)  # (P, 1 + F)
    mean, scale = X.mean(0), X.std(0)
    mean[0], scale[0] = 0.0, 1.0
    scale[scale == 0] = 1.0
    Z = (X - mean) / scale
    w = np.zeros(X.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-Z @ w))
        gradient = Z.T @ (p - y) + ridge * w
        hessian = (Z * (p * (1 - p))[:, None]).T @ Z + ridge * np.eye(len(w))
        step = np.linalg.solve(hessian, gradient)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    weights = w / scale
    weights[0] = w[0] - float((w[1:] * mean[1:] / scale[1:]).sum())
    return Calibration(features, tuple(float(v) for v in weights), float(threshold_deg), int(len(y)))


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
