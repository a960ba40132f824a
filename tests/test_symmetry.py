"""Appearance symmetries from a mesh and its colours, and the rotation error up to them."""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline.meshsets import procedural
from pipeline.meshsets.symmetry import angle_deg, appearance_symmetries, axis_rotation, symmetric_error_deg


def coloured(mesh, colour=(200, 200, 200, 255)):
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=colour)
    return mesh


def test_a_plain_cylinder_is_continuously_symmetric_about_its_axis():
    S = appearance_symmetries(coloured(trimesh.creation.cylinder(radius=0.3, height=1.0, sections=64)))
    about_z = [R for R in S if np.allclose(R @ [0, 0, 1], [0, 0, 1], atol=0.05)]
    assert len(about_z) >= 36 and np.allclose(S[0], np.eye(3))
    assert any(np.allclose(R @ [0, 0, 1], [0, 0, -1], atol=0.05) for R in S)  # and end over end


def test_a_box_has_its_three_half_turns_and_colour_breaks_them():
    box = coloured(trimesh.creation.box(extents=[1.0, 0.6, 0.3]))
    assert len(appearance_symmetries(box)) == 4
    # one face painted: the half turns that move it are gone
    box.visual.face_colors[box.face_normals[:, 0] > 0.9] = [255, 0, 0, 255]
    S = appearance_symmetries(box)
    assert len(S) == 2 and np.allclose(S[1] @ [1, 0, 0], [1, 0, 0], atol=0.05)


def test_the_procedural_objects_have_no_symmetry():
    for category in ("mug", "teapot", "chair"):
        assert len(appearance_symmetries(procedural.make_object(category, 0, f"{category}_0002"))) == 1


def test_error_up_to_symmetry_forgives_exactly_the_symmetric_answers():
    rng = np.random.default_rng(0)
    R_q, R_r = Rotation.random(2, random_state=1).as_matrix()
    dR_gt = R_r @ R_q.T
    S = axis_rotation(np.array([0.0, 0.0, 1.0]), np.pi)  # the object looks the same turned half about z
    symmetries = np.stack([np.eye(3), S])
    # the camera pose the images cannot tell apart from R_q: the object turned by S
    dR_alias = R_r @ (R_q @ S).T
    assert angle_deg(dR_alias, dR_gt) > 30
    assert symmetric_error_deg(dR_alias, dR_gt, R_r, symmetries) == pytest.approx(0.0, abs=1e-4)
    assert symmetric_error_deg(dR_alias, dR_gt, R_r, symmetries[:1]) == pytest.approx(angle_deg(dR_alias, dR_gt))
    other = Rotation.random(random_state=rng.integers(1000)).as_matrix()
    assert symmetric_error_deg(other, dR_gt, R_r, symmetries) <= angle_deg(other, dR_gt) + 1e-9


def test_a_thin_part_breaks_the_symmetry_of_a_plain_body():
    """A plain teapot's spout and handle are a few per cent of its surface, and still tell its turns apart."""
    for i in range(4):
        mesh = procedural.make_object("teapot", 0, f"teapot_{i:04d}", appearance={"plain": 1.0})
        assert len(appearance_symmetries(mesh)) == 1
    body = coloured(trimesh.creation.cylinder(radius=0.3, height=1.0, sections=64))
    assert len(appearance_symmetries(body)) > 30
