"""Metric arithmetic on hand-made rotations."""
import numpy as np
import pytest
import torch

from sacpose.geometry import angular_error_deg, axis_angle_to_matrix
from sacpose.metrics import accuracy_curve, per_angle_bin, per_group, summarise_errors


def _errors_of(angles_deg, axis=(0.0, 0.0, 1.0)):
    """Errors of predictions that are off by known angles about ``axis``."""
    gt = axis_angle_to_matrix(torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)).expand(len(angles_deg), 3, 3)
    axis = torch.tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    offsets = axis_angle_to_matrix(torch.deg2rad(torch.tensor(angles_deg, dtype=torch.float64))[:, None] * axis)
    return angular_error_deg(gt, offsets @ gt).numpy()


def test_ten_degrees_counts_in_acc15_and_twenty_does_not():
    errors = _errors_of([10.0, 20.0])
    assert np.allclose(errors, [10.0, 20.0], atol=1e-6)
    summary = summarise_errors(errors)
    assert summary["acc15"] == 0.5 and summary["acc30"] == 1.0
    assert summary["mae_deg"] == pytest.approx(15.0) and summary["pairs"] == 2


def test_summary_of_known_errors():
    errors = _errors_of([5.0, 25.0, 40.0, 170.0], axis=(1.0, 2.0, 2.0 / 3.0))
    summary = summarise_errors(errors)
    assert summary["mae_deg"] == pytest.approx(60.0, abs=1e-6)
    assert summary["median_deg"] == pytest.approx(32.5, abs=1e-6)
    assert summary["acc15"] == 0.25 and summary["acc30"] == 0.5


def test_groups_and_bins():
    errors = np.array([1.0, 50.0, 3.0, 20.0])
    by_category = per_group(errors, ["mug", "mug", "car", "car"])
    assert list(by_category) == ["car", "mug"]
    assert by_category["mug"]["mae_deg"] == 25.5 and by_category["car"]["acc15"] == 0.5
    bins = per_angle_bin(errors, np.array([5.0, 14.9, 15.0, 89.0]), bin_deg=15.0)
    assert list(bins) == ["0-15", "15-30", "75-90"]
    assert bins["0-15"]["pairs"] == 2 and bins["75-90"]["mae_deg"] == 20.0


def test_accuracy_curve_is_monotone_and_ends_at_one():
    curve = accuracy_curve(np.array([0.5, 10.0, 100.0, 179.0]))
    values = [p["accuracy"] for p in curve]
    assert values[0] == 0.0 and values[-1] == 1.0 and values == sorted(values)
    assert curve[11]["accuracy"] == 0.5  # below 11 deg: 0.5 and 10


def test_empty_and_bad_input():
    assert summarise_errors(np.array([]))["mae_deg"] is None
    with pytest.raises(ValueError, match="1-D"):
        summarise_errors(np.zeros((2, 2)))


def test_fractional_thresholds_and_bins_get_distinct_keys():
    from sacpose.metrics import per_angle_bin, summarise_errors
    s = summarise_errors(np.array([5.0, 10.0, 20.0]), thresholds_deg=(7.5, 7.0, 15.0))
    assert s["acc7p5"] == pytest.approx(1 / 3) and s["acc7"] == pytest.approx(1 / 3) and s["acc15"] == pytest.approx(2 / 3)
    bins = per_angle_bin(np.array([1.0, 2.0, 3.0]), np.array([1.0, 8.0, 16.0]), bin_deg=7.5)
    assert list(bins) == ["0-7.5", "7.5-15", "15-22.5"]
