"""research confidence: the wSVD residual and the logistic fit it ranks pairs with."""
import numpy as np
import torch

from research.confidence_probe import fit_logistic, fit_residual
from sacpose.geometry import rotation_6d_to_matrix


def test_residual_is_zero_for_the_true_rotation_and_grows_with_a_wrong_one():
    torch.manual_seed(0)
    R = rotation_6d_to_matrix(torch.randn(4, 6, dtype=torch.float64))  # (4, 3, 3)
    q = torch.randn(4, 50, 3, dtype=torch.float64)
    r = q @ R.mT + torch.tensor([0.3, -0.2, 1.0], dtype=torch.float64)  # moved and shifted: the centroids absorb it
    w = torch.rand(4, 50, dtype=torch.float64)
    assert fit_residual(q, r, w, R).abs().max() < 1e-12
    wrong = rotation_6d_to_matrix(torch.randn(4, 6, dtype=torch.float64))
    assert (fit_residual(q, r, w, wrong) > 0.1).all()
    noisy = fit_residual(q, r + 0.05 * torch.randn_like(r), w, R)
    assert ((noisy > 0) & (noisy < 0.01)).all()


def test_logistic_fit_weights_the_feature_that_separates_the_classes():
    rng = np.random.default_rng(0)
    informative, noise = rng.normal(size=2000), rng.normal(size=2000)
    y = (informative + 0.3 * rng.normal(size=2000) < 0).astype(np.float64)  # low values are the positives
    w = fit_logistic(np.stack([informative, noise], 1), y)
    assert w[1] < -2.0 and abs(w[2]) < 0.2
