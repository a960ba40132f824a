"""sacpose.preprocess and sacpose.image_geometry: in-plane turn folded into R, square crop, resize and pad, background."""
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from sacpose.image_geometry import crop_transform, mask_outline, rotation_about, warp
from sacpose.preprocess import (canonical_turn_deg, composite, fold_inplane, prepare_view, unfold_turns, image_to_float,
                                mask_to_float)
from render.camera import inplane_rotation
from tests.synthetic_views import intrinsics, look_at

N = 96


def project(K, R, t, X):
    x = K @ (R @ X + t)
    return x[:2] / x[2]


def blob(size, centre, sigma=1.5):
    """(size, size) uint8 Gaussian spot centred on continuous point ``centre`` (pixel centres at +0.5)."""
    v, u = np.mgrid[0:size, 0:size] + 0.5
    return np.round(255 * np.exp(-((u - centre[0]) ** 2 + (v - centre[1]) ** 2) / (2 * sigma ** 2))).astype(np.uint8)


def centroid(channel):
    v, u = np.mgrid[0:channel.shape[0], 0:channel.shape[1]] + 0.5
    w = channel.astype(np.float64)
    return np.array([(u * w).sum() / w.sum(), (v * w).sum() / w.sum()])


@pytest.fixture
def camera():
    position = np.array([1.2, -0.9, 0.7])
    R = look_at(position)
    return intrinsics(N), R, -R @ position


def test_rotation_about_matches_opencv():
    ours = rotation_about(33.0, (48.0, 40.0))[:2]
    assert np.allclose(ours, cv2.getRotationMatrix2D((48.0, 40.0), 33.0, 1.0))
    # 90 deg counter-clockwise on screen: a point right of the centre goes up (smaller v)
    assert np.allclose(rotation_about(90.0, (0.0, 0.0)) @ [1, 0, 1], [0, -1, 1])


@pytest.mark.parametrize("theta", [37.0, -120.0, 180.0])
def test_inplane_turn_of_image_is_folded_into_R(camera, theta):
    """Turn the image, turn the label: the marker projects where the turned image shows it."""
    K, R, t = camera
    X = np.array([0.25, -0.1, 0.3])
    u = project(K, R, t, X)
    turned = warp(blob(N, u), rotation_about(theta, (N / 2, N / 2)), N)
    R_turned, t_turned = fold_inplane(R, theta), inplane_rotation(theta) @ t
    expected = project(K, R_turned, t_turned, X)
    assert np.linalg.norm(centroid(turned) - expected) < 0.05
    assert np.allclose(R_turned @ R_turned.T, np.eye(3)) and np.isclose(np.linalg.det(R_turned), 1)
    if abs(theta) != 180:  # the other sign is far off (at 180 deg both signs agree)
        wrong = project(K, inplane_rotation(-theta) @ R, inplane_rotation(-theta) @ t, X)
        assert np.linalg.norm(centroid(turned) - wrong) > 5


def test_turned_crop_puts_marker_where_the_folded_label_projects(camera):
    """The full prepare_view (turn, crop around the turned mask, resize): marker lands on the label."""
    K, R, t = camera
    X = np.array([0.05, 0.1, -0.05])
    u = project(K, R, t, X)
    rgba = np.zeros((N, N, 4), np.uint8)
    v_idx, u_idx = np.mgrid[0:N, 0:N] + 0.5
    body = ((u_idx - u[0] - 6) / 22) ** 2 + ((v_idx - u[1] + 3) / 11) ** 2 < 1  # an off-centre ellipse
    rgba[..., 3] = body * 255
    rgba[..., 0] = body * 60
    rgba[..., 1] = blob(N, u) * body  # the marker, inside the object
    theta = 65.0
    image, mask, transform = prepare_view(rgba, 64, theta_deg=theta)
    turn = rotation_about(theta, (N / 2, N / 2))
    label = project(K, fold_inplane(R, theta), inplane_rotation(theta) @ t, X)  # turned image coords from the label
    expected = (transform @ np.linalg.inv(turn) @ [*label, 1])[:2]  # the crop part of the transform
    found = centroid(image[1].numpy() * (image[1].numpy() > 0.2))
    assert np.linalg.norm(found - expected) < 0.3
    # the crop is the square box of the turned mask: it touches two opposite sides of the output
    rows, cols = np.nonzero(mask[0].numpy())
    assert (cols.min() <= 1 and cols.max() >= 62) or (rows.min() <= 1 and rows.max() >= 62)


def test_square_box_resize_and_pad_keeps_aspect():
    rgba = np.zeros((64, 64, 4), np.uint8)
    rgba[20:30, 10:50] = (200, 100, 50, 255)  # 40 x 10 px object
    image, mask, transform = prepare_view(rgba, 32)
    rows, cols = np.nonzero(mask[0].numpy())
    assert (cols.min(), cols.max()) == (0, 31)  # long side fills the output
    assert (rows.min(), rows.max()) == (12, 19)  # 10 px * 0.8 = 8 rows, centred (padding above and below)
    assert np.allclose(transform @ [30, 25, 1], [16, 16, 1])  # box centre to the output centre
    assert image.dtype == mask.dtype == torch.float32
    assert tuple(image.shape) == (3, 32, 32) and tuple(mask.shape) == (1, 32, 32)
    assert np.allclose(image[:, 16, 16].numpy(), np.array([200, 100, 50]) / 255, atol=1e-6)
    assert image[:, 2, 16].abs().sum() == 0  # padding is black without a background
    assert set(np.unique(mask.numpy())) <= {0.0, 1.0}


def test_mask_outline_is_pixel_exact_and_offset():
    mask = np.zeros((20, 20), np.uint8)
    mask[3:7, 5:12] = 1
    outline = mask_outline(mask, offset=(100, 200))
    assert np.allclose(outline.min(0), [105, 203]) and np.allclose(outline.max(0), [112, 207])
    assert mask_outline(np.zeros((5, 5), np.uint8)).shape == (0, 2)


def test_stored_crop_with_offset_equals_full_image():
    rng = np.random.default_rng(0)
    full = np.zeros((80, 80, 4), np.uint8)
    full[30:55, 20:70, :3] = rng.integers(0, 256, (25, 50, 3))
    full[30:55, 20:70, 3] = 255
    crop = full[30:55, 20:70].copy()
    for theta in (0.0, 41.0):
        a = prepare_view(full, 48, theta_deg=theta)
        b = prepare_view(crop, 48, image_size=80, theta_deg=theta, offset=(20, 30))
        assert np.array_equal(a[0].numpy(), b[0].numpy()) and np.array_equal(a[1].numpy(), b[1].numpy())


def test_empty_mask_boxes_the_whole_image():
    transform = crop_transform(np.zeros((0, 2)), 32, image_size=64)
    assert np.allclose(transform @ [0, 0, 1], [0, 0, 1]) and np.allclose(transform @ [64, 64, 1], [32, 32, 1])


def test_background_goes_behind_the_mask_only():
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[2:6, 2:6] = (255, 0, 0, 255)
    background = np.full((8, 8, 3), (0, 0, 255), np.uint8)
    out, alpha = composite(rgba, background)
    assert out.shape == (3, 8, 8) and out.dtype == np.float32 and np.array_equal(alpha, rgba[..., 3])
    assert np.allclose(out[:, 3, 3], [1, 0, 0]) and np.allclose(out[:, 0, 0], [0, 0, 1])
    assert out.min() >= 0 and out.max() <= 1
    soft = rgba // 2
    soft[..., 3] += 1  # coverage 128/255 at the object: premultiplied colour 127 over the background
    half, _ = composite(soft, background)
    assert np.allclose(half[:, 3, 3], [127 / 255, 0, 127 / 255], atol=0.01)
    plain, _ = composite(rgba)
    assert np.allclose(plain[:, 0, 0], 0) and np.allclose(plain[:, 3, 3], [1, 0, 0])


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="rgba must be"):
        prepare_view(np.zeros((8, 8, 3), np.uint8), 8)
    with pytest.raises(ValueError, match="background must be"):
        prepare_view(np.zeros((8, 8, 4), np.uint8), 8, background=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="R must have shape"):
        fold_inplane(np.eye(2), 10.0)


def test_uint8_view_is_the_float_view_before_scaling():
    rgba = np.zeros((64, 64, 4), np.uint8)
    rgba[20:40, 10:50] = (200, 100, 50, 255)
    background = np.full((32, 32, 3), (0, 40, 255), np.uint8)
    image, mask, transform = prepare_view(rgba, 32, theta_deg=30.0, background=background)
    image8, mask8, transform8 = prepare_view(rgba, 32, theta_deg=30.0, background=background, uint8=True)
    assert image8.dtype == mask8.dtype == torch.uint8 and np.array_equal(transform, transform8)
    assert torch.equal(image_to_float(image8), image) and torch.equal(mask_to_float(mask8, image), mask)
    assert image_to_float(image) is image  # float input passes through


def test_model_gives_the_same_rotation_for_uint8_and_float_images():
    from sacpose.model import SACPose
    from tests.tiny import TINY_LOSS, TINY_MODEL

    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, n_kpt=4), TINY_LOSS).eval()
    query8 = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    ref8 = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    dR8 = model.predict_rotation(query8, ref8)
    dR = model.predict_rotation(query8.float() / 255, ref8.float() / 255)
    # x * (1/255) and x / 255 differ in the last bit; through the network that is ~1e-6, seed-dependent
    assert torch.allclose(dR8, dR, atol=1e-5)


def lit_object(size=96, angle_deg=25.0):
    """(size, size, 4) RGBA: an elongated object shaded brighter towards ``angle_deg``, smoothly, as a light
    from that side shades a rounded body."""
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    a = np.deg2rad(angle_deg)
    along = (xx - size / 2) * np.cos(a) + (yy - size / 2) * np.sin(a)
    across = -(xx - size / 2) * np.sin(a) + (yy - size / 2) * np.cos(a)
    inside = (along / (size / 3)) ** 2 + (across / (size / 8)) ** 2 <= 1
    light = np.clip(130 + 120 * along / (size / 3), 0, 255)
    rgba = np.zeros((size, size, 4), np.uint8)
    rgba[..., :3] = np.where(inside, light, 0)[..., None]
    rgba[..., 3] = inside * 255
    return rgba


@pytest.mark.parametrize("angle", [25.0, -60.0, 100.0])
def test_canonical_turn_undoes_any_inplane_turn(angle):
    rgba = lit_object(angle_deg=angle)
    canonical = canonical_turn_deg(rgba)
    for theta in (0.0, 30.0, -75.0, 120.0, 179.0, -150.0):
        turned = warp(rgba, rotation_about(theta, (N / 2, N / 2)), N)
        total = theta + canonical_turn_deg(turned)
        assert abs((total - canonical + 180.0) % 360.0 - 180.0) < 1.0, (angle, theta)


def test_canonical_pose_has_the_bright_side_straight_down():
    rgba = lit_object(angle_deg=25.0)
    turned = warp(rgba, rotation_about(canonical_turn_deg(rgba), (N / 2, N / 2)), N)
    assert abs(canonical_turn_deg(turned)) < 1.0  # already canonical
    rows, cols = np.nonzero(turned[..., 3] >= 128)
    bright_rows, bright_cols = np.nonzero(turned[..., 0] > 200)
    assert bright_rows.mean() > rows.mean() + 10 and abs(bright_cols.mean() - cols.mean()) < 1.5
    assert canonical_turn_deg(np.zeros((8, 8, 4), np.uint8)) == 0.0  # empty
    flat = np.zeros((8, 8, 4), np.uint8)
    flat[2:6, 2:6] = 255
    assert canonical_turn_deg(flat) == 0.0  # no shading, no orientation
    with pytest.raises(ValueError, match="rgba"):
        canonical_turn_deg(np.zeros((8, 8), np.uint8))


def test_canonical_turn_follows_the_shading_not_the_outline():
    """A round body with a handle low on its right, both lit from below: the handle's pixels correlate the
    outline's x with its brightness, which pulled the intensity centroid's offset (the turn before) 36 deg
    off; every shading gradient points down, so the turn is the light's alone, at any in-plane turn."""
    yy, xx = np.mgrid[0:N, 0:N] + 0.5
    body = (xx - 36) ** 2 + (yy - 48) ** 2 < 24 ** 2
    handle = (xx > 50) & (xx < 92) & (np.abs(yy - 74) < 8) & ~body
    light = np.clip(70 + 150 * (yy - 16) / 64, 0, 255)  # brighter towards the bottom
    grey = np.where(body | handle, light, 0)
    rgba = np.dstack([grey] * 3 + [(body | handle) * 255]).astype(np.uint8)
    assert abs(canonical_turn_deg(rgba)) < 0.5
    for theta in (45.0, -120.0, 170.0):
        turned = warp(rgba, rotation_about(theta, (N / 2, N / 2)), N)
        assert abs((theta + canonical_turn_deg(turned) + 180.0) % 360.0 - 180.0) < 0.5


def test_canonical_turn_reads_a_photo_at_a_renders_scale():
    """An object box above CANONICAL_MAX_SIDE is shrunk before its gradients are read: the same object at
    4x the size, or placed anywhere on a larger canvas, turns the same."""
    import cv2
    from sacpose.preprocess import CANONICAL_MAX_SIDE

    rgba = lit_object(angle_deg=-60.0)
    big = cv2.resize(rgba, (4 * N, 4 * N), interpolation=cv2.INTER_LINEAR)
    assert 4 * N > CANONICAL_MAX_SIDE
    canvas = np.zeros((6 * N, 6 * N, 4), np.uint8)
    canvas[N:5 * N, 2 * N:6 * N] = big
    assert abs(canonical_turn_deg(big) - canonical_turn_deg(rgba)) < 1.0
    assert canonical_turn_deg(canvas) == pytest.approx(canonical_turn_deg(big), abs=1e-6)


def test_unfold_turns_inverts_folding_both_images():
    rng = np.random.default_rng(0)
    for _ in range(5):
        R_q, R_r = (np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(2))
        R_q, R_r = R_q * np.linalg.det(R_q), R_r * np.linalg.det(R_r)
        t_q, t_r = rng.uniform(-180, 180, 2)
        folded = fold_inplane(R_r, t_r) @ fold_inplane(R_q, t_q).T
        assert np.allclose(unfold_turns(folded, t_q, t_r), R_r @ R_q.T, atol=1e-12)


def test_canonical_turn_strength_tells_shading_from_flat_colour(caplog):
    """Lit from one side the turn is well defined; a flat-coloured object gives no cue and predict says so."""
    import logging
    from sacpose.preprocess import CANONICAL_MIN_STRENGTH, canonical_turn_strength

    size = 64
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    disc = ((xx - 32) ** 2 + (yy - 32) ** 2 < 20 ** 2)
    lit = np.clip(255 * (0.3 + 0.7 * yy / size), 0, 255)  # brighter towards the bottom
    shaded = np.dstack([np.where(disc, lit, 0)] * 3 + [disc * 255]).astype(np.uint8)
    flat = np.dstack([disc * 180] * 3 + [disc * 255]).astype(np.uint8)
    assert canonical_turn_strength(shaded) > 5 * CANONICAL_MIN_STRENGTH
    assert canonical_turn_strength(flat) < 1e-6
    assert canonical_turn_strength(np.zeros((8, 8, 4), np.uint8)) == 0.0

    import torch
    from sacpose import SACPose
    from sacpose.predict import predict
    from tests.tiny import TINY_LOSS, TINY_MODEL
    torch.manual_seed(0)
    model = SACPose(replace(TINY_MODEL, keypoints="dense", canonical_inplane=True), TINY_LOSS).eval()
    with caplog.at_level(logging.WARNING, logger="sacpose.predict"):
        predict(model, shaded, shaded)
        assert "canonical-turn strength" not in caplog.text
        predict(model, shaded, flat)
    assert "reference image: its shading barely shows" in caplog.text


def test_the_loaders_numpy_rz_is_geometry_rot_z():
    from sacpose.geometry import rot_z
    from sacpose.preprocess import _rz
    for theta in (-179.0, -90.0, -12.5, 0.0, 33.0, 90.0, 180.0):
        assert np.allclose(_rz(theta), rot_z(torch.tensor(np.deg2rad(theta), dtype=torch.float64)).numpy(), atol=1e-15)
