"""Camera conventions and sampling (pure numpy; no renderer)."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from render.camera import (inplane_rotation, intrinsics, look_at, make_camera, project_points, rot_z,
                           sample_cameras, sample_directions)
from render.config import RenderConfig
from render.lighting import sample_lighting


def test_intrinsics_protocol_lens():
    K = intrinsics(256, 49.1)
    # 49.1 deg horizontal FoV is (about) a 35 mm lens on a 32 mm sensor: f = 256 * 35 / 32 = 280 px.
    assert K[0, 0] == pytest.approx(128.0 / np.tan(np.deg2rad(24.55)))
    assert K[0, 0] == pytest.approx(280.0, abs=0.3)
    assert K[0, 0] == K[1, 1]
    assert (K[0, 2], K[1, 2]) == (128.0, 128.0)
    with pytest.raises(ValueError):
        intrinsics(256, 180.0)


@pytest.mark.parametrize("position", [(2.0, 0.0, 0.0), (0.3, -1.7, 0.9), (-1.0, 0.5, -1.2), (0.0, 0.0, 2.0)])
def test_look_at_is_opencv(position):
    R = look_at(np.array(position))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    camera = make_camera(np.array(position), 256, 49.1)
    np.testing.assert_allclose(camera.position, position, atol=1e-12)
    uv, z = camera.project(np.zeros((1, 3)))
    np.testing.assert_allclose(uv[0], (128.0, 128.0), atol=1e-9)  # looks at the origin
    assert z[0] == pytest.approx(np.linalg.norm(position))
    if abs(position[2]) < 1.9:  # world up appears up in the image (smaller v), x to the right of y-down
        uv_up, _ = camera.project(np.array([[0.0, 0.0, 0.1]]))
        assert uv_up[0, 1] < 128.0


def test_look_at_right_hand_side():
    # Camera on -y looking along +y with z up: world +x is image right, world +z image up.
    camera = make_camera(np.array([0.0, -2.0, 0.0]), 100, 60.0)
    uv, _ = camera.project(np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.2]]))
    assert uv[0, 0] > 50.0 and uv[0, 1] == pytest.approx(50.0)
    assert uv[1, 1] < 50.0 and uv[1, 0] == pytest.approx(50.0)


def test_inplane_rotation_matches_cv2_ccw():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.5, 0.5, size=(20, 3))
    base = make_camera(np.array([1.2, -0.8, 0.9]), 256, 49.1)
    for theta in (30.0, -75.0, 180.0):
        rolled = make_camera(np.array([1.2, -0.8, 0.9]), 256, 49.1, roll_deg=theta)
        np.testing.assert_allclose(rolled.R, inplane_rotation(theta) @ base.R, atol=1e-12)
        np.testing.assert_allclose(rolled.R, rot_z(-np.deg2rad(theta)) @ base.R, atol=1e-12)
        uv, _ = base.project(points)
        uv_rolled, _ = rolled.project(points)
        # cv2's matrix, positive angle = counter-clockwise on screen (y down), centre W/2.
        M = cv2.getRotationMatrix2D((128.0, 128.0), theta, 1.0)
        np.testing.assert_allclose(uv @ M[:, :2].T + M[:, 2], uv_rolled, atol=1e-9)


def test_project_points_shape_error():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project_points(np.eye(3), np.eye(3), np.zeros(3), np.zeros((4, 2)))


def test_directions_uniform_on_sphere():
    d = sample_directions(np.random.default_rng(0), 40_000)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=0.015)
    np.testing.assert_allclose(d.T @ d / len(d), np.eye(3) / 3, atol=0.01)  # isotropic second moment
    # Equal-area bands of z hold equal counts (uniform on the sphere <=> z uniform).
    counts, _ = np.histogram(d[:, 2], bins=8, range=(-1, 1))
    assert counts.min() > 0.9 * len(d) / 8 and counts.max() < 1.1 * len(d) / 8
    # And azimuth is uniform.
    counts, _ = np.histogram(np.arctan2(d[:, 1], d[:, 0]), bins=8, range=(-np.pi, np.pi))
    assert counts.min() > 0.9 * len(d) / 8


def test_elevation_limits_and_radius():
    rng = np.random.default_rng(3)
    cameras = sample_cameras(rng, 500, 64, 49.1, (1.5, 2.2), elevation_range_deg=(0.0, 30.0))
    positions = np.array([c.position for c in cameras])
    radius = np.linalg.norm(positions, axis=1)
    elevation = np.degrees(np.arcsin(positions[:, 2] / radius))
    assert radius.min() >= 1.5 and radius.max() <= 2.2
    assert elevation.min() >= -1e-9 and elevation.max() <= 30.0 + 1e-9
    assert radius.max() - radius.min() > 0.6


def test_roll_range_rolls_about_optical_axis():
    rng = np.random.default_rng(4)
    cameras = sample_cameras(rng, 50, 64, roll_range_deg=(-180.0, 180.0))
    for camera in cameras:
        # Still looking at the origin whatever the roll.
        uv, _ = camera.project(np.zeros((1, 3)))
        np.testing.assert_allclose(uv[0], (32.0, 32.0), atol=1e-9)
    ups = np.array([c.R[1] for c in cameras])  # image-down axes differ once rolled
    assert np.abs(ups[:, 2]).min() < 0.5


def test_sampling_is_deterministic_per_generator():
    a = sample_cameras(np.random.default_rng([0, 42]), 12, 64)
    b = sample_cameras(np.random.default_rng([0, 42]), 12, 64)
    c = sample_cameras(np.random.default_rng([0, 43]), 12, 64)
    assert all(np.array_equal(x.R, y.R) and np.array_equal(x.t, y.t) for x, y in zip(a, b))
    assert not np.allclose(a[0].R, c[0].R)
    la, lb = sample_lighting(np.random.default_rng(5)), sample_lighting(np.random.default_rng(5))
    assert np.array_equal(la.direction, lb.direction) and la.intensity == lb.intensity


def test_lighting_ranges():
    rng = np.random.default_rng(6)
    for _ in range(100):
        light = sample_lighting(rng, (2.0, 4.0), (10.0, 90.0), (0.3, 0.6))
        assert 2.0 <= light.intensity <= 4.0 and 0.3 <= light.ambient <= 0.6
        assert np.linalg.norm(light.direction) == pytest.approx(1.0)
        assert -light.direction[2] >= np.sin(np.deg2rad(10.0)) - 1e-9  # comes from above


@pytest.mark.parametrize("kwargs, key", [
    ({"radius_range": (2.0, 1.5)}, "render.radius_range"),
    ({"radius_range": (0.6, 1.0)}, "render.radius_range"),
    ({"elevation_range_deg": (10.0, 100.0)}, "render.elevation_range_deg"),
    ({"ambient_range": (0.5, 0.1)}, "render.ambient_range"),
])
def test_config_rejects_bad_ranges(kwargs, key):
    with pytest.raises(ValueError, match=key):
        RenderConfig(**kwargs)


def test_fill_lights_and_gloss_leave_the_key_light_and_draw_from_their_own_stream():
    def draw(**options):
        key_rng, look_rng = np.random.default_rng([5, 1]), np.random.default_rng([5, 2])
        return sample_lighting(key_rng, look_rng=look_rng, **options)

    plain, lit = draw(), draw(fill_lights=3, gloss_p=1.0)
    np.testing.assert_array_equal(plain.direction, lit.direction)
    assert plain.intensity == lit.intensity and plain.fills == () and plain.roughness == 0.8
    assert 0.15 <= lit.roughness <= 0.5
    counts = {len(sample_lighting(np.random.default_rng(s), fill_lights=2, look_rng=np.random.default_rng(s + 100)).fills)
              for s in range(20)}
    assert counts == {0, 1, 2}
    for direction, strength in lit.fills:
        assert np.isclose(np.linalg.norm(direction), 1.0) and 0.2 * lit.intensity <= strength <= 0.6 * lit.intensity
