"""research errors: error bands per set, and the axis of the large errors in the query camera's frame."""
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from research.error_modes import error_axes, error_modes, main
from sacpose.geometry import axis_angle_to_matrix


def rotations(axis_angle: np.ndarray) -> np.ndarray:
    return axis_angle_to_matrix(torch.as_tensor(axis_angle, dtype=torch.float64)).numpy()


def test_error_axes_recover_a_known_error_rotation_even_at_a_half_turn():
    truth = rotations(np.random.default_rng(0).normal(size=(5, 3)))  # (5, 3, 3), float64
    axes = np.array([[0, 0, 1], [1, 0, 0], [0.6, 0.0, 0.8], [0, 1, 0], [0.48, 0.6, 0.64]])
    angles = np.radians([179.9, 40.0, 180.0, 10.0, 120.0])
    predicted = truth @ rotations(axes * angles[:, None])  # dR_pred = dR_gt E
    angle, axis = error_axes(truth, predicted)
    assert angle == pytest.approx(np.degrees(angles), abs=1e-6)
    assert np.abs(np.sum(axis * axes, axis=1)) == pytest.approx(np.ones(5), abs=1e-6)  # the axis, up to its sign


def test_in_plane_half_turns_and_viewpoint_errors_are_told_apart(tmp_path):
    rng = np.random.default_rng(0)
    n = 200
    truth = rotations(rng.normal(size=(2 * n, 3)))
    in_plane = rotations(np.column_stack([rng.normal(0, 0.1, (n, 2)), np.full(n, np.pi * 0.95)]))  # about z
    tilted = rotations(np.column_stack([np.full(n, np.pi * 0.9), rng.normal(0, 0.1, (n, 2))]))  # about x
    small = rotations(rng.normal(0, 0.1, (n, 3)))  # under 30 deg
    runs = {}
    for name, errors in {"flips": in_plane, "tilts": tilted}.items():
        gt = truth
        pred = np.concatenate([truth[:n] @ errors, truth[n:] @ small])
        table = pa.table({"split": ["test"] * (2 * n), "method": ["sacpose"] * (2 * n),
                          "dR_gt": list(gt.reshape(-1, 9)), "dR_pred": list(pred.reshape(-1, 9))})
        (tmp_path / name).mkdir()
        pq.write_table(table, tmp_path / name / "predictions.parquet")
        runs[name] = error_modes(tmp_path / name)["test"]
    for modes in runs.values():
        assert modes["share_over_120"] == pytest.approx(0.5) and modes["share_under_30"] == pytest.approx(0.5)
        assert sum(modes[f"mae_from_{b}_deg"] for b in ("under_30", "30_to_120", "over_120")) == \
            pytest.approx(modes["mae_deg"])
    assert runs["flips"]["over_120_view_axis"] > 0.95 and runs["tilts"]["over_120_view_axis"] < 0.2
    assert main([str(tmp_path / "flips"), "--json", str(tmp_path / "out.json")]) == 0
    assert main([str(tmp_path / "missing")]) == 2  # no predictions: a clear error, not a traceback
