"""A confidence that predicts the error: the evidence of the model's answers, calibrated to P(error < 30 deg)."""
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sacpose.checkpoint import load_model, save_model
from sacpose.confidence import (Calibration, answer_spread_deg, auroc, available_features, fit_calibration,
                                match_evidence, reliability)
from sacpose.geometry import chordal_mean
from sacpose.model import SACPose
from tests.tiny import TINY_LOSS, TINY_MODEL, tiny_params_sections


def test_spread_is_zero_for_agreeing_answers_and_the_turn_for_two_opposite_ones():
    R = torch.from_numpy(Rotation.random(3, random_state=0).as_matrix())  # (B, 3, 3)
    same = R.expand(4, 3, 3, 3)
    assert answer_spread_deg(same, chordal_mean(same)).abs().max() < 1e-4
    turn = torch.from_numpy(Rotation.from_rotvec([0, 0, np.radians(20)]).as_matrix())
    pair = torch.stack([R @ turn, R @ turn.T])  # 20 deg either side of R
    assert torch.allclose(answer_spread_deg(pair, chordal_mean(pair)), torch.full((3,), 20.0, dtype=pair.dtype),
                          atol=1e-3)


def test_auroc_counts_how_often_a_right_pair_outscores_a_wrong_one():
    assert auroc([0.9, 0.8, 0.2, 0.1], [True, True, False, False]) == 1.0
    assert auroc([0.1, 0.2, 0.8, 0.9], [True, True, False, False]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    assert auroc([0.9, 0.1, 0.5], [True, False, False]) == 1.0 and auroc([0.3, 0.2], [True, True]) is None


def test_fit_recovers_a_known_logistic_law():
    rng = np.random.default_rng(0)
    spread = rng.uniform(0, 60, 20000)
    truth = Calibration(("log_spread",), (3.0, -1.2), threshold_deg=30.0, pairs=0)
    correct = rng.random(len(spread)) < truth.probability({"spread_deg": spread})
    error = np.where(correct, 10.0, 50.0)  # only which side of 30 deg matters
    fitted = fit_calibration({"spread_deg": spread}, error)
    assert fitted.features == ("log_spread",)
    assert fitted.weights[0] == pytest.approx(3.0, abs=0.3) and fitted.weights[1] == pytest.approx(-1.2, abs=0.1)
    bins = reliability(fitted.probability({"spread_deg": spread}), correct)
    assert all(abs(b["predicted"] - b["observed"]) < 0.05 for b in bins if b["pairs"] > 500)


def test_fit_recovers_a_law_of_three_features_and_uses_only_the_evidence_at_hand():
    rng = np.random.default_rng(1)
    evidence = {"spread_deg": rng.uniform(0, 60, 30000), "fit_residual": rng.uniform(0.01, 1.0, 30000),
                "match_peak": rng.uniform(0, 1, 30000)}
    truth = Calibration(("log_spread", "log_fit_residual", "match_peak"), (1.0, -0.8, -1.5, 2.5), 30.0, 0)
    correct = rng.random(30000) < truth.probability(evidence)
    fitted = fit_calibration(evidence, np.where(correct, 10.0, 50.0))
    assert fitted.features == truth.features and np.allclose(fitted.weights, truth.weights, atol=0.15)
    # the fit folds its standardisation back: raw evidence in, the truth's probabilities out
    assert np.abs(fitted.probability(evidence) - truth.probability(evidence)).max() < 0.03
    no_match_head = {"spread_deg": evidence["spread_deg"], "fit_residual": np.full(30000, np.nan),
                     "match_peak": np.full(30000, np.nan)}
    assert available_features(no_match_head) == ("log_spread",)


def test_a_stored_calibration_of_the_spread_alone_still_loads_and_bad_ones_are_named():
    old = Calibration.from_dict({"a": 2.0, "b": -0.7, "threshold_deg": 30.0, "pairs": 100})
    assert old == Calibration(("log_spread",), (2.0, -0.7), 30.0, 100)
    assert old.probability({"spread_deg": np.array([0.0])})[0] == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert Calibration.from_dict(old.to_dict()) == old
    with pytest.raises(ValueError, match="unknown features"):
        Calibration(("sharpness",), (0.0, 1.0), 30.0, 1)
    with pytest.raises(ValueError, match="2 weights for 2 features"):
        Calibration(("log_spread", "match_peak"), (0.0, 1.0), 30.0, 1)


def test_match_evidence_is_zero_residual_for_points_one_rotation_maps_and_grows_with_noise():
    R = torch.from_numpy(Rotation.random(2, random_state=3).as_matrix()).float()  # (D, 3, 3)
    x_q = torch.randn(2, 50, 3, generator=torch.Generator().manual_seed(0))
    x_r = x_q @ R.mT + torch.tensor([0.3, -0.2, 0.1])  # one rotation (and a shift the centring removes)
    weights = torch.rand(2, 50, generator=torch.Generator().manual_seed(1))
    sharp = torch.log(torch.eye(50).expand(2, 50, 50) * 0.98 + 0.0004)  # (D, K, K) near one-to-one matches
    exact = match_evidence(x_q, x_r, weights, R, sharp)
    assert exact["fit_residual"].max() < 1e-5 and torch.allclose(exact["match_peak"], torch.full((2,), 0.9804), atol=1e-3)
    noisy = match_evidence(x_q, x_r + 0.3 * torch.randn(2, 50, 3, generator=torch.Generator().manual_seed(2)),
                           weights, R, torch.full((2, 50, 50), float(np.log(1 / 50))))
    assert (noisy["fit_residual"] > 0.1).all() and torch.allclose(noisy["match_peak"], torch.full((2,), 1 / 50))


def test_the_model_reports_the_spread_with_several_answers_and_keeps_its_calibration(tmp_path):
    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, test_time_views="mirror_swap"), TINY_LOSS).eval()
    images = torch.rand(2, 2, 3, 32, 32)
    out = model.estimate(images[0], images[1])
    assert out["spread_deg"].shape == (2,) and (out["spread_deg"] >= 0).all()
    assert "spread_deg" not in model.estimate(images[0], images[1], views="given")
    model.calibration = Calibration(("log_spread",), (2.0, -0.7), threshold_deg=30.0, pairs=100)
    save_model(tmp_path / "model.pt", model, tiny_params_sections(test_time_views="mirror_swap"))
    loaded, meta = load_model(tmp_path / "model.pt")
    assert loaded.calibration == model.calibration and meta["confidence_calibration"]["pairs"] == 100
    save_model(tmp_path / "plain.pt", SACPose(TINY_MODEL, TINY_LOSS), tiny_params_sections())
    assert load_model(tmp_path / "plain.pt")[0].calibration is None


def test_predict_reports_the_calibrated_probability(tmp_path):
    from sacpose.predict import predict
    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, test_time_views="mirror_swap"), TINY_LOSS).eval()
    rgba = np.random.default_rng(0).integers(0, 255, (2, 48, 48, 4)).astype(np.uint8)
    rgba[..., 3] = 255
    uncalibrated = predict(model, rgba[0], rgba[1])
    model.calibration = Calibration(("log_spread",), (2.0, -0.7), threshold_deg=30.0, pairs=100)
    calibrated = predict(model, rgba[0], rgba[1])
    assert calibrated.spread_deg == pytest.approx(uncalibrated.spread_deg)
    assert calibrated.confidence == pytest.approx(float(model.calibration.probability(
        {"spread_deg": np.array([calibrated.spread_deg])})[0]))


def test_a_matching_model_reports_its_fit_and_predict_reads_all_three(tmp_path):
    from sacpose.predict import model_inputs, predict
    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, points="match", keypoints="dense", test_time_views="mirror_swap"), TINY_LOSS).eval()
    images = torch.rand(2, 3, 3, 32, 32)
    out = model.estimate(images[0], images[1])
    for name in ("spread_deg", "fit_residual", "match_peak"):
        assert out[name].shape == (3,) and torch.isfinite(out[name]).all()
    assert ((out["match_peak"] > 0) & (out["match_peak"] <= 1)).all() and (out["fit_residual"] >= 0).all()
    model.calibration = Calibration(("log_spread", "log_fit_residual", "match_peak"), (0.5, -0.3, -0.8, 1.5), 30.0, 10)
    rgba = np.random.default_rng(0).integers(0, 255, (2, 48, 48, 4)).astype(np.uint8)
    rgba[..., 3] = 255
    answer = predict(model, rgba[0], rgba[1])
    query, ref = (model_inputs(v, 32)[0][None] for v in rgba)  # what predict feeds the model
    seen = {k: v.double().numpy() for k, v in model.estimate(query, ref).items()}
    assert answer.confidence == pytest.approx(float(model.calibration.probability(seen)[0]))
    assert answer.spread_deg == pytest.approx(float(seen["spread_deg"][0]))
    save_model(tmp_path / "m.pt", model, tiny_params_sections(points="match", keypoints="dense", test_time_views="mirror_swap"))
    assert load_model(tmp_path / "m.pt")[0].calibration == model.calibration
