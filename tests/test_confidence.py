"""A confidence that predicts the error: the test-time answers' spread, calibrated to P(error < 30 deg)."""
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from sacpose.checkpoint import load_model, save_model
from sacpose.confidence import Calibration, answer_spread_deg, auroc, fit_calibration, reliability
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
    truth = Calibration(a=3.0, b=-1.2, threshold_deg=30.0, pairs=0)
    correct = rng.random(len(spread)) < truth.probability(spread)
    error = np.where(correct, 10.0, 50.0)  # only which side of 30 deg matters
    fitted = fit_calibration(spread, error)
    assert fitted.a == pytest.approx(3.0, abs=0.3) and fitted.b == pytest.approx(-1.2, abs=0.1)
    bins = reliability(fitted.probability(spread), correct)
    assert all(abs(b["predicted"] - b["observed"]) < 0.05 for b in bins if b["pairs"] > 500)


def test_the_model_reports_the_spread_with_several_answers_and_keeps_its_calibration(tmp_path):
    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, test_time_views="mirror_swap"), TINY_LOSS).eval()
    images = torch.rand(2, 2, 3, 32, 32)
    out = model.estimate(images[0], images[1])
    assert out["spread_deg"].shape == (2,) and (out["spread_deg"] >= 0).all()
    assert "spread_deg" not in model.estimate(images[0], images[1], views="given")
    model.calibration = Calibration(a=2.0, b=-0.7, threshold_deg=30.0, pairs=100)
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
    model.calibration = Calibration(a=2.0, b=-0.7, threshold_deg=30.0, pairs=100)
    calibrated = predict(model, rgba[0], rgba[1])
    assert calibrated.spread_deg == pytest.approx(uncalibrated.spread_deg)
    assert calibrated.confidence == pytest.approx(float(model.calibration.probability(calibrated.spread_deg)))
