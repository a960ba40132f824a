"""Surface-point targets of L_geo: rendered depth -> object-centred points in each (turned) camera's axes."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.pairs.loader import PairDataset
from pipeline.pairs import augment as aug
from tests.synthetic_views import MARKER, MARKER_RADIUS, body_axes, build_packed


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    return build_packed(tmp_path_factory.mktemp("surface"), depth=True)


def surface_residual(object_id: str, world: np.ndarray) -> np.ndarray:
    """|implicit - 1| of the nearer of the object's ellipsoid and marker sphere at world points (N, 3)."""
    body = np.abs(np.linalg.norm(world / body_axes(object_id), axis=1) - 1)
    marker = np.abs(np.linalg.norm((world - MARKER) / MARKER_RADIUS, axis=1) - 1)
    return np.minimum(body, marker)


@pytest.mark.parametrize("theta", [0.0, 37.0, -120.0])
def test_per_pixel_points_lie_on_the_surface_in_the_turned_camera(packed, theta):
    size = 64
    ds = PairDataset(packed["shards"] / "train", size, augment=False, points_grid=size)  # one pixel a patch
    for view in range(0, len(ds.view_R), 7):
        object_id = ds.pairs["object_id"][int(np.flatnonzero(ds.pairs["query"] == view)[0])] \
            if np.any(ds.pairs["query"] == view) else None
        if object_id is None:
            continue
        _, _, R_turned, _, (points, weight) = ds._image(view, aug.Perturbation(theta_deg=theta))
        world = points[weight >= 1] @ R_turned  # R'^T applied to row vectors: back to the object frame
        assert len(world) > 50
        residual = surface_residual(object_id, world)
        # the nearest render pixel's depth at a resampled position: a fraction of a pixel off the surface
        assert np.median(residual) < 0.03 and np.mean(residual < 0.1) > 0.95, (view, theta, np.median(residual))
        # and not by chance: the unturned R misses the surface once the image is turned
        if theta:
            wrong = surface_residual(object_id, points[weight >= 1] @ ds.view_R[view])
            assert np.mean(wrong) > 2 * np.mean(residual), (np.mean(wrong), np.mean(residual))


def test_patch_points_follow_the_pair_rotation(packed):
    """dR maps the query's surface points onto the reference's visible surface (nearest neighbours)."""
    ds = PairDataset(packed["shards"] / "train", 64, seed=3, points_grid=16, inplane_p=1.0)
    near, far = [], []
    for index in range(0, len(ds), 5):
        s = ds[(0, index)]
        q = s["query_points"].numpy()[s["query_points_weight"].numpy() > 0]
        r = s["ref_points"].numpy()[s["ref_points_weight"].numpy() > 0]
        dR = s["dR"].numpy()
        near.append(np.median(np.linalg.norm((q @ dR.T)[:, None] - r[None], axis=-1).min(1)))
        far.append(np.median(np.linalg.norm(q[:, None] - r[None], axis=-1).min(1)))
    # the ellipsoids are nearly symmetric, so even dR = I lands close: the margin is modest
    assert np.median(near) < 0.04 and np.median(near) < 0.7 * np.median(far), (np.median(near), np.median(far))


def test_views_without_depth_give_zero_weight(tmp_path):
    paths = build_packed(tmp_path, depth=False)
    s = PairDataset(paths["shards"] / "train", 64, points_grid=4)[0]
    assert s["query_points"].shape == (16, 3) and not s["query_points_weight"].any()


def test_points_grid_must_divide_the_input(packed):
    with pytest.raises(ValueError, match="points_grid"):
        PairDataset(packed["shards"] / "train", 64, points_grid=5)
