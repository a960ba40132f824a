"""CO3D v2: PyTorch3D's camera convention to the project's and back, on hand-made cameras and on the
project's renders written as a CO3D fixture; bad annotations as errors naming the file or counted skips."""
from __future__ import annotations

import gzip
import json
import logging
import shutil

import numpy as np
import pytest

from pipeline.formats.co3d import opencv_from_pytorch3d, pytorch3d_from_opencv, read_co3d
from pipeline.formats.real_export import export_co3d
from pipeline.formats.real_views import RealDataError
from tests.real_fixtures import CATEGORIES, TRIM_TOP, intrinsics, rendered, rotation  # noqa: F401


def p3d_pixel(X, R, T, focal, principal, hw):
    """Where PyTorch3D's documented model puts world point X: X_view = X @ R + T (row vectors),
    NDC = f * X_view[:2] / z + p, and in ndc_isotropic NDC (+1, +1) is the top-left corner of the
    central min(H, W) square, +x pointing left and +y up."""
    view = X @ R + T
    ndc = np.asarray(focal) * view[:2] / view[2] + np.asarray(principal)
    h, w = hw
    s = min(h, w) / 2
    return np.array([w / 2 - ndc[0] * s, h / 2 - ndc[1] * s])


def test_hand_made_camera_points_right_and_down_as_opencv():
    # OpenCV camera 5 units in front of the origin, looking along world +z, 100 x 80 photo
    R, t = np.eye(3), np.array([0.0, 0.0, 5.0])
    K = np.array([[60.0, 0.0, 47.0], [0.0, 60.0, 43.0], [0.0, 0.0, 1.0]])
    R_p, T_p, focal, principal = pytorch3d_from_opencv(R, t, K, (80, 100))
    assert np.allclose(R_p, np.diag([-1.0, -1.0, 1.0])) and np.allclose(T_p, [0, 0, 5])
    assert np.allclose(focal, [60 / 40, 60 / 40])  # isotropic: the short side (80 px) spans 2 NDC units
    assert np.allclose(principal, [(50 - 47) / 40, (40 - 43) / 40])
    right_down = np.array([1.0, 0.5, 0.0])  # right of and below the axis in OpenCV
    view = right_down @ R_p + T_p
    assert view[0] < 0 and view[1] < 0  # PyTorch3D: x left, y up
    uv = K @ (R @ right_down + t)
    assert np.allclose(p3d_pixel(right_down, R_p, T_p, focal, principal, (80, 100)), uv[:2] / uv[2])
    back = opencv_from_pytorch3d(R_p, T_p, focal, principal, (80, 100))
    assert all(np.allclose(a, b) for a, b in zip(back, (R, t, K)))


def test_v1_norm_image_bounds_scales_each_axis_by_its_side():
    _, _, K = opencv_from_pytorch3d(np.eye(3), np.zeros(3), [2.0, 3.0], [0.5, -0.25], (80, 100),
                                    "ndc_norm_image_bounds")
    assert np.allclose(K, [[100.0, 0.0, 50 - 25], [0.0, 120.0, 40 + 10], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="intrinsics_format 'screen'"):
        opencv_from_pytorch3d(np.eye(3), np.zeros(3), [1, 1], [0, 0], (8, 8), "screen")


@pytest.fixture(scope="module")
def co3d(rendered, tmp_path_factory):
    root = tmp_path_factory.mktemp("co3d") / "co3d"
    sequences = export_co3d(rendered["views"], root, trim_top=TRIM_TOP)
    return {"root": root, "sequences": sequences, **rendered}


@pytest.fixture
def broken(co3d, tmp_path):
    root = tmp_path / "co3d"
    shutil.copytree(co3d["root"], root)
    return root


def rewrite(path, change):
    frames = json.loads(gzip.decompress(path.read_bytes()))
    change(frames)
    path.write_bytes(gzip.compress(json.dumps(frames).encode()))


def test_round_trip_through_pytorch3d_gives_the_rendered_cameras(co3d):
    views, info = read_co3d(co3d["root"], CATEGORIES)
    assert info == {"sequences": 3, "frames": 24, "skipped": {}}
    frames = json.loads(gzip.decompress((co3d["root"] / "car" / "frame_annotations.jgz").read_bytes()))
    assert frames[0]["viewpoint"]["intrinsics_format"] == "ndc_isotropic"
    assert frames[0]["image"]["size"] == [64 - TRIM_TOP, 64]
    assert abs(frames[0]["viewpoint"]["principal_point"][1]) > 0.1  # the trim moved it off centre
    for view in views:
        category, sequence = view.unit.split("/")
        number = int(view.rgb_path.stem.removeprefix("frame"))
        record = co3d["records"][(sequence, number)]
        assert view.group == category == record["category"]
        assert np.abs(view.R - rotation(record)).max() < 1e-6
        expected_K = intrinsics(record) - np.array([[0, 0, 0], [0, 0, TRIM_TOP], [0, 0, 0]])
        assert np.abs(view.K - expected_K).max() < 1e-6
        assert np.allclose(view.cam_pos, record["cam_pos"])
        assert view.mask_path.is_file() and view.rgb_path.is_file()


def test_sequences_per_category_draws_from_the_seed(co3d):
    views, info = read_co3d(co3d["root"], ["car"], sequences_per_category=1, seed=3)
    assert info["sequences"] == 1 and len(views) == 8


def test_missing_annotation_file_is_an_error_naming_it(broken):
    (broken / "mug" / "frame_annotations.jgz").unlink()
    with pytest.raises(RealDataError, match=r"mug/frame_annotations\.jgz: missing"):
        read_co3d(broken, CATEGORIES)


def test_unknown_category_is_an_error_naming_it(co3d):
    with pytest.raises(RealDataError, match=r"category 'kite' not found"):
        read_co3d(co3d["root"], ["car", "kite"])


def test_missing_mask_and_empty_mask_are_counted_skips(broken, caplog):
    (broken / "car" / "car_0000" / "masks" / "frame000002.png").unlink()
    rewrite(broken / "chair" / "frame_annotations.jgz", lambda frames: frames[3]["mask"].update(mass=0.0))
    with caplog.at_level(logging.WARNING, logger="pipeline.formats.co3d"):
        views, info = read_co3d(broken, CATEGORIES)
    assert info["skipped"] == {"missing_mask": 1, "empty_mask": 1} and len(views) == 22
    assert "car_0000/masks/frame000002.png: missing_mask" in caplog.text


def test_zero_focal_length_is_an_error_naming_the_file(broken):
    rewrite(broken / "car" / "frame_annotations.jgz",
            lambda frames: frames[1]["viewpoint"].update(focal_length=[0.0, 0.0]))
    with pytest.raises(RealDataError, match=r"car/frame_annotations\.jgz: sequence 'car_0000' frame 1: focal "
                                            r"length .* not invertible"):
        read_co3d(broken, CATEGORIES)
