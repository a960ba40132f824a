"""Both backends against the camera convention and against each other.

The marker test is what makes the rotation labels trustworthy: small coloured spheres at
known 3D positions must appear in the image exactly where K, R, t project them. The
agreement test renders one asymmetric object with pyrender and with Blender from the same
cameras and compares silhouettes.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from render import BlenderConfig, RenderConfig, RendererUnavailable, make_renderer, sample_cameras
from render import egl as egl_module
from render.camera import make_camera
from render.lighting import DEFAULT_LIGHTING

SIZE = 128
MARKERS = {  # position -> pure colour; asymmetric so a mirrored or transposed image cannot pass
    "red": ((0.42, 0.05, -0.1), (255, 0, 0)),
    "green": ((-0.1, 0.38, 0.12), (0, 255, 0)),
    "blue": ((0.05, -0.12, 0.45), (0, 0, 255)),
    "white": ((-0.33, -0.28, -0.22), (255, 255, 255)),
}
MARKER_RADIUS = 0.035
BACKENDS = [
    pytest.param(RenderConfig(image_size=SIZE), id="pyrender"),
    pytest.param(RenderConfig(image_size=SIZE, backend="blender"), id="workbench"),
    pytest.param(RenderConfig(image_size=SIZE, backend="blender",
                              blender=BlenderConfig(engine="cycles", samples=8)), id="cycles"),
]


def marker_mesh() -> trimesh.Trimesh:
    parts = []
    for centre, colour in MARKERS.values():
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=MARKER_RADIUS)
        sphere.apply_translation(centre)
        sphere.visual.vertex_colors = np.tile([*colour, 255], (len(sphere.vertices), 1)).astype(np.uint8)
        parts.append(sphere)
    return trimesh.util.concatenate(parts)


def asymmetric_mesh() -> trimesh.Trimesh:
    """An L of boxes with a ball on one arm: no rotation or mirror maps it to itself."""
    parts = [trimesh.creation.box(extents=(1.0, 0.25, 0.2)),
             trimesh.creation.box(extents=(0.2, 0.6, 0.2),
                                  transform=trimesh.transformations.translation_matrix((-0.4, 0.3, 0.0))),
             trimesh.creation.icosphere(subdivisions=3, radius=0.18)]
    parts[2].apply_translation((0.35, 0.0, 0.25))
    mesh = trimesh.util.concatenate(parts)
    mesh.visual.vertex_colors = np.tile([200, 120, 60, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def classify(rgb: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """Pixels of each marker colour (shading scales channels, it does not mix them)."""
    x = rgb.astype(np.float64)
    r, g, b = x[..., 0], x[..., 1], x[..., 2]
    top = x.max(axis=-1)
    bright = mask & (top > 25)
    return {
        "red": bright & (r > 2.5 * np.maximum(g, b)),
        "green": bright & (g > 2.5 * np.maximum(r, b)),
        "blue": bright & (b > 2.5 * np.maximum(r, g)),
        "white": bright & (x.min(axis=-1) > 0.75 * top),
    }


def centroid(region: np.ndarray) -> np.ndarray:
    """Centroid of a pixel region in continuous coordinates (pixel (i, j) spans [j, j+1) x [i, i+1))."""
    rows, cols = np.nonzero(region)
    return np.array([cols.mean() + 0.5, rows.mean() + 0.5])


@pytest.fixture(scope="module")
def marker_cameras():
    return sample_cameras(np.random.default_rng(11), 6, SIZE, radius_range=(1.5, 2.2))


@pytest.mark.parametrize("config", BACKENDS)
def test_markers_appear_where_projected(config, marker_cameras):
    mesh = marker_mesh()
    with make_renderer(config) as renderer:
        views = renderer.render(mesh, marker_cameras, DEFAULT_LIGHTING)
    found = 0
    for camera, view in zip(marker_cameras, views):
        regions = classify(view.rgb, view.mask)
        for name, (centre, _) in MARKERS.items():
            uv, _ = camera.project(np.array([centre]))
            # A sphere of radius r at distance d spans about f r / d pixels; skip occluded ones.
            expected_px = np.pi * (camera.K[0, 0] * MARKER_RADIUS / np.linalg.norm(camera.position - centre)) ** 2
            if regions[name].sum() < 0.5 * expected_px:
                continue
            error = np.linalg.norm(centroid(regions[name]) - uv[0])
            assert error < 1.0, f"{name} marker {error:.2f} px from its projection in view {camera.position}"
            found += 1
    assert found >= 0.75 * len(MARKERS) * len(marker_cameras), f"only {found} markers found"


def test_markers_roll_with_inplane_rotation():
    """An image rendered with roll theta equals the unrolled image turned CCW by theta (cv2)."""
    config = RenderConfig(image_size=SIZE)
    position = np.array([1.1, -1.3, 0.6])
    mesh = asymmetric_mesh()
    with make_renderer(config) as renderer:
        base, rolled = renderer.render(mesh, [make_camera(position, SIZE, 49.1),
                                              make_camera(position, SIZE, 49.1, roll_deg=35.0)], DEFAULT_LIGHTING)
    # cv2 pixel indices have centres at integers: the continuous centre W/2 is index W/2 - 0.5.
    M = cv2.getRotationMatrix2D((SIZE / 2 - 0.5, SIZE / 2 - 0.5), 35.0, 1.0)
    turned = cv2.warpAffine(base.mask.astype(np.uint8) * 255, M, (SIZE, SIZE), flags=cv2.INTER_LINEAR) > 127
    iou = (turned & rolled.mask).sum() / (turned | rolled.mask).sum()
    assert iou > 0.97


@pytest.mark.parametrize("config", BACKENDS[1:])
def test_blender_agrees_with_pyrender(config):
    mesh = asymmetric_mesh()
    cameras = sample_cameras(np.random.default_rng(5), 4, SIZE)
    with make_renderer(RenderConfig(image_size=SIZE, save_depth=True)) as renderer:
        reference = renderer.render(mesh, cameras, DEFAULT_LIGHTING)
    config = RenderConfig(image_size=SIZE, backend="blender", blender=config.blender, save_depth=True)
    with make_renderer(config) as renderer:
        views = renderer.render(mesh, cameras, DEFAULT_LIGHTING)
    for a, b in zip(reference, views):
        iou = (a.mask & b.mask).sum() / (a.mask | b.mask).sum()
        assert iou > 0.9
        assert np.linalg.norm(centroid(a.mask) - centroid(b.mask)) < 1.0
        both = a.mask & b.mask
        assert np.median(np.abs(a.depth[both] - b.depth[both])) < 0.01  # same z-depth convention


@pytest.mark.parametrize("config", BACKENDS)
def test_same_inputs_same_pixels(config):
    mesh = asymmetric_mesh()
    cameras = sample_cameras(np.random.default_rng(8), 3, SIZE)
    with make_renderer(config) as renderer:
        first = renderer.render(mesh, cameras, DEFAULT_LIGHTING)
        renderer.render(marker_mesh(), cameras, DEFAULT_LIGHTING)  # another object in between
        second = renderer.render(mesh, cameras, DEFAULT_LIGHTING)
    for a, b in zip(first, second):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.mask, b.mask)
    for view in first:  # black background: nothing outside the silhouette but the anti-aliased fringe
        assert view.mask.any()
        near = cv2.dilate(view.mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # Cycles filter: 1.5 px
        assert not view.rgb[~near].any()


def test_pyrender_fresh_renderer_same_pixels():
    mesh = asymmetric_mesh()
    cameras = sample_cameras(np.random.default_rng(9), 2, SIZE)
    config = RenderConfig(image_size=SIZE)
    views = []
    for _ in range(2):
        with make_renderer(config) as renderer:
            views.append(renderer.render(mesh, cameras, DEFAULT_LIGHTING))
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(*views))


def test_black_object_is_masked_from_depth():
    mesh = asymmetric_mesh()
    mesh.visual.vertex_colors = np.tile([0, 0, 0, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    camera = make_camera(np.array([0.0, -2.0, 0.5]), SIZE, 49.1)
    with make_renderer(RenderConfig(image_size=SIZE)) as renderer:
        (view,) = renderer.render(mesh, [camera], DEFAULT_LIGHTING)
    assert view.mask.sum() > 1000  # a colour threshold would find (almost) nothing


def test_blender_frees_datablocks_per_object():
    config = RenderConfig(image_size=32, backend="blender")
    cameras = sample_cameras(np.random.default_rng(2), 1, 32)
    with make_renderer(config) as renderer:
        renderer.render(asymmetric_mesh(), cameras, DEFAULT_LIGHTING)
        after_one = renderer.datablock_counts()
        for _ in range(3):
            renderer.render(marker_mesh(), cameras, DEFAULT_LIGHTING)
        assert renderer.datablock_counts() == after_one


def test_missing_egl_is_a_clear_error(monkeypatch):
    monkeypatch.setattr(egl_module, "EGL_LIBRARIES", ("libEGL-missing-for-test.so.1",))
    assert "cannot be loaded" in egl_module.egl_problem()
    with pytest.raises(RendererUnavailable, match=r"Blender Workbench needs EGL.*libegl1"):
        make_renderer(RenderConfig(backend="blender"))  # raises before any bpy process starts
    monkeypatch.setattr(egl_module, "OSMESA_LIBRARIES", ("libOSMesa-missing-for-test.so",))
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    from render.pyrender_backend import select_platform
    with pytest.raises(RendererUnavailable, match=r"libEGL cannot be loaded.*libOSMesa cannot be loaded"):
        select_platform()


def test_blender_without_the_blender_extra_is_a_clear_error(monkeypatch):
    """bpy and OpenEXR are the optional `blender` extra (make repro's pyrender run installs neither)."""
    import importlib.util
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "bpy" else real_find_spec(name, *a))
    with pytest.raises(RendererUnavailable, match=r"blender needs bpy, which the 'blender' extra installs.*\[blender\]"):
        make_renderer(RenderConfig(backend="blender"))


def textured_square() -> trimesh.Trimesh:
    """A unit square in the z = 0 plane facing +z, textured with four coloured quadrants."""
    from PIL import Image

    vertices = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])  # v = 0 is the image's bottom row
    image = np.zeros((64, 64, 3), np.uint8)
    image[:32, :32] = (255, 0, 0)  # top left
    image[:32, 32:] = (0, 255, 0)  # top right
    image[32:, :32] = (0, 0, 255)  # bottom left
    image[32:, 32:] = (255, 255, 255)  # bottom right
    visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return trimesh.Trimesh(vertices, faces, visual=visual, process=False)


@pytest.mark.parametrize("config", BACKENDS)
def test_texture_orientation(config):
    camera = make_camera(np.array([0.0, 0.0, 2.0]), SIZE, 49.1)  # image right = +x, image up = +y
    with make_renderer(config) as renderer:
        (view,) = renderer.render(textured_square(), [camera], DEFAULT_LIGHTING)
    regions = classify(view.rgb, view.mask)
    for name, point in {"red": (-0.25, 0.25), "green": (0.25, 0.25), "blue": (-0.25, -0.25),
                        "white": (0.25, -0.25)}.items():
        uv, _ = camera.project(np.array([[point[0], point[1], 0.0]]))
        u, v = np.floor(uv[0]).astype(int)
        assert regions[name][v, u], f"{name} quadrant not at its projection: rgb {view.rgb[v, u]}"
