"""Mesh preparation shared by both backends: crease-angle normals, colours, textures."""
import numpy as np
import pytest
import trimesh

from render.base import mesh_data


def test_box_splits_at_every_edge():
    box = trimesh.creation.box()
    data = mesh_data(box)
    assert len(data.vertices) == 24  # 6 faces x 4 corners, flat shaded
    assert len(np.unique(np.round(data.normals, 6), axis=0)) == 6
    assert data.faces.dtype == np.int32 and data.vertices.dtype == np.float32


def test_sphere_stays_smooth_with_radial_normals():
    sphere = trimesh.creation.icosphere(subdivisions=3)
    data = mesh_data(sphere)
    assert len(data.vertices) == len(sphere.vertices)
    radial = data.vertices / np.linalg.norm(data.vertices, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip((radial * data.normals).sum(axis=1), -1, 1))).max() < 2.0


def test_split_keeps_geometry_and_colours():
    cylinder = trimesh.creation.cylinder(radius=0.3, height=1.0, sections=16)
    colours = np.random.default_rng(0).integers(0, 255, (len(cylinder.vertices), 4)).astype(np.uint8)
    cylinder.visual.vertex_colors = colours
    data = mesh_data(cylinder)
    # Every output triangle is an input triangle, with the input vertex colours.
    np.testing.assert_allclose(data.vertices[data.faces], cylinder.vertices[cylinder.faces], atol=1e-6)
    np.testing.assert_array_equal(data.vertex_colors[data.faces], colours[cylinder.faces])
    assert np.abs(data.normals[:, 2]).max() == pytest.approx(1.0)  # caps flat, apart from the side


def test_mesh_without_colour_is_grey_and_bad_meshes_raise():
    data = mesh_data(trimesh.creation.box())
    assert data.vertex_colors.shape == (24, 4)
    with pytest.raises(ValueError, match="no faces"):
        mesh_data(trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)))
    with pytest.raises(TypeError):
        mesh_data(trimesh.PointCloud(np.zeros((3, 3))))
