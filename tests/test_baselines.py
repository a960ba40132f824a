"""The SIFT baseline recovers a known rotation from a rendered textured pair."""
import cv2
import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from render import RenderConfig, make_renderer
from render.camera import Camera, intrinsics, look_at
from render.lighting import sample_lighting
from sacpose.baselines import SiftBaseline
from sacpose.geometry import angular_error_deg


def _textured_box():
    mesh = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    mesh = mesh.subdivide().subdivide()
    rng = np.random.default_rng(0)
    # high-contrast blobs at several scales: something SIFT can hold on to
    noise = sum(cv2.resize(rng.random((2**k, 2**k)), (1024, 1024), interpolation=cv2.INTER_CUBIC) for k in range(4, 8))
    blobs = np.where(noise > np.median(noise), 230, 25).astype(np.uint8)
    image = Image.fromarray(np.stack([blobs, blobs // 2 + 60, 255 - blobs], axis=-1))
    uv = 0.5 + 0.45 * (mesh.vertices[:, :2] + 0.6 * mesh.vertices[:, 2:3])
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=image)
    return mesh


def _camera(position, size):
    R = look_at(np.asarray(position, dtype=float))
    return Camera(K=intrinsics(size, 49.1), R=R, t=-R @ np.asarray(position, dtype=float), image_size=size)


@pytest.fixture(scope="module")
def rendered_pair():
    size = 256
    cameras = [_camera([1.2, -1.3, 0.8], size), _camera([1.5, -0.9, 0.9], size)]
    lighting = sample_lighting(np.random.default_rng(1))
    with make_renderer(RenderConfig(image_size=size, antialias=True)) as renderer:  # smooth edges help SIFT
        views = renderer.render(_textured_box(), cameras, lighting)
    return cameras, views


def test_sift_recovers_a_known_rotation(rendered_pair):
    (cam_q, cam_r), (view_q, view_r) = rendered_pair
    dR_gt = cam_r.R @ cam_q.R.T
    result = SiftBaseline()(view_q.rgb, view_r.rgb, cam_q.K, cam_r.K, view_q.mask, view_r.mask)
    gt_angle = angular_error_deg(torch.eye(3, dtype=torch.float64), torch.from_numpy(dR_gt)).item()
    error = angular_error_deg(torch.from_numpy(dR_gt), torch.from_numpy(result.dR)).item()
    assert not result.fallback and result.matches >= 30
    assert gt_angle > 10 and error < 3.0, (gt_angle, error)


def test_sift_on_a_crop_uses_crop_adjusted_intrinsics(rendered_pair):
    """The intrinsics evaluate gives SIFT for a model-style crop (the crop transform times K, as
    pipeline.evaluation.scoring.sift_view computes them) recover the rotation; the full image's K does not."""
    from sacpose.preprocess import prepare_view
    (cam_q, cam_r), (view_q, view_r) = rendered_pair
    crops = []
    for view in (view_q, view_r):
        rgba = np.dstack([view.rgb, (view.mask > 0).astype(np.uint8) * 255])
        image, mask, transform = prepare_view(rgba, 224, rgba.shape[0])
        crops.append(((image.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8), mask[0].numpy() > 0.5, transform))
    (crop_q, _, T_q), (crop_r, _, T_r) = crops
    dR_gt = torch.from_numpy(cam_r.R @ cam_q.R.T)
    result = SiftBaseline()(crop_q, crop_r, T_q @ cam_q.K, T_r @ cam_r.K)
    assert angular_error_deg(dR_gt, torch.from_numpy(result.dR)).item() < 4.0
    assert not np.allclose(T_q @ cam_q.K, cam_q.K)  # the crop does move and scale the principal point


def test_sift_without_texture_falls_back_to_identity():
    blank = np.zeros((128, 128, 3), dtype=np.uint8)
    K = intrinsics(128, 49.1)
    result = SiftBaseline()(blank, blank, K, K)
    assert result.fallback and np.array_equal(result.dR, np.eye(3))
