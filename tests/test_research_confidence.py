"""research confidence: each subset of the calibration's features, fitted on validation, ranked elsewhere."""
import numpy as np

from research.confidence_probe import FEATURE_SETS, compare


def synthetic_evidence(seed: int, pairs: int = 3000) -> dict[str, np.ndarray]:
    """Pairs whose error only the match peak predicts: the spread and the residual are noise."""
    rng = np.random.default_rng(seed)
    peak = rng.uniform(0, 1, pairs)
    error = np.where(peak + 0.2 * rng.normal(size=pairs) > 0.5, 10.0, 60.0)
    return {"spread_deg": rng.uniform(0, 40, pairs), "fit_residual": rng.uniform(0.05, 1, pairs),
            "match_peak": peak, "error_deg": error}


def test_the_informative_feature_ranks_held_out_pairs_and_the_noise_does_not():
    results = compare(synthetic_evidence(0), {"held_out": synthetic_evidence(1)})
    assert set(results) == set(FEATURE_SETS)
    assert results["peak"]["held_out"] > 0.85 and results["spread+residual+peak"]["held_out"] > 0.85
    assert abs(results["spread"]["held_out"] - 0.5) < 0.05 and abs(results["residual"]["held_out"] - 0.5) < 0.05
    assert len(results["spread+residual+peak"]["weights"]) == 4  # a bias and one per feature
