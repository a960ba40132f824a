"""Real meshes load as they are: every part of an object folder, each part with its own material.

The fixture is an object of two parts side by side: a textured plate whose texture coordinates
tile (u, v in [0, 3]) and an untextured box of one material colour. Rendered together, each part's
pixels must equal the part rendered alone; flattening the parts into one mesh (re-packing their
textures into one atlas) changes the textured part's pixels, which is what the test guards against.
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.meshsets.sources import discover_folder, index_external
from pipeline.meshsets.loading import load_normalized_mesh, load_normalized_parts
from pipeline.params import MeshesConfig
from render.camera import make_camera
from render.config import RenderConfig
from render.lighting import DEFAULT_LIGHTING

SIZE = 96


def textured_plate() -> trimesh.Trimesh:
    """A plate at x < 0 facing +z whose UVs run 0..3: the checker texture tiles three times."""
    plate = trimesh.creation.box(extents=[0.8, 0.8, 0.05])
    plate.apply_translation([-0.5, 0, 0])
    uv = (plate.vertices[:, :2] - plate.vertices[:, :2].min(axis=0)) / 0.8 * 3.0  # (V, 2) in [0, 3]
    checker = np.zeros((16, 16, 3), np.uint8)
    checker[:8, :8], checker[8:, 8:] = (230, 40, 40), (230, 40, 40)
    checker[:8, 8:], checker[8:, :8] = (40, 200, 60), (40, 200, 60)
    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(checker))
    plate.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(checker), material=material)
    return plate


def plain_box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=[0.5, 0.5, 0.5])
    box.apply_translation([0.5, 0, 0])
    box.visual = trimesh.visual.ColorVisuals(box, face_colors=[40, 60, 220, 255])
    return box


@pytest.fixture()
def two_part_object(tmp_path):
    folder = tmp_path / "set" / "thing" / "obj"
    folder.mkdir(parents=True)
    textured_plate().export(folder / "a_plate.glb")
    plain_box().export(folder / "b_box.glb")
    (tmp_path / "set" / "thing" / "other.glb").write_bytes(plain_box().export(file_type="glb"))
    return tmp_path / "set"


def test_a_folder_of_parts_is_one_object_of_every_part(two_part_object):
    objects = {o.object_id: o for o in discover_folder(two_part_object)}
    assert set(objects) == {"thing_obj", "thing_other"}
    row = index_external(objects["thing_obj"], MeshesConfig(source=str(two_part_object)))
    assert row["status"] == "ok", row["reason"]
    assert row["mesh_path"] == str(two_part_object / "thing" / "obj")  # the folder, not its first file
    assert row["n_faces"] == 24  # both boxes, 12 triangles each
    parts = load_normalized_parts(row["mesh_path"], row["transform"])
    assert len(parts) == 2
    assert parts[0].visual.kind == "texture" and parts[1].visual.kind != "texture"  # each its own material
    merged = np.concatenate([p.vertices for p in parts])
    assert np.max(merged.max(axis=0) - merged.min(axis=0)) == pytest.approx(1.0)  # normalised as one object
    assert len(load_normalized_mesh(row["mesh_path"], row["transform"]).faces) == 24


def test_folder_without_mesh_is_rejected_with_a_reason(tmp_path):
    (tmp_path / "set" / "thing" / "empty").mkdir(parents=True)
    (tmp_path / "set" / "thing" / "empty" / "notes.txt").write_text("no mesh here")
    (obj,) = discover_folder(tmp_path / "set")
    row = index_external(obj, MeshesConfig(source=str(tmp_path / "set")))
    assert row["status"] == "rejected" and "no mesh file" in row["reason"]


@pytest.fixture(scope="module")
def renderer():
    from render.pyrender_backend import PyrenderRenderer
    from render.egl import RendererUnavailable
    try:
        r = PyrenderRenderer(RenderConfig(image_size=SIZE))
    except RendererUnavailable as err:
        pytest.skip(str(err))
    yield r
    r.close()


def test_each_part_renders_as_it_does_alone(two_part_object, renderer):
    (obj,) = [o for o in discover_folder(two_part_object) if o.object_id == "thing_obj"]
    row = index_external(obj, MeshesConfig(source=str(two_part_object)))
    plate, box = load_normalized_parts(row["mesh_path"], row["transform"])
    camera = make_camera(np.array([0.3, -0.4, 2.0]), SIZE, 49.1)
    (together,) = renderer.render([plate, box], [camera], DEFAULT_LIGHTING)
    (plate_alone,) = renderer.render(plate, [camera], DEFAULT_LIGHTING)
    (box_alone,) = renderer.render(box, [camera], DEFAULT_LIGHTING)
    assert plate_alone.mask.sum() > 300 and box_alone.mask.sum() > 300
    assert not (plate_alone.mask & box_alone.mask).any()  # side by side: no part hides the other
    np.testing.assert_array_equal(together.mask, plate_alone.mask | box_alone.mask)
    np.testing.assert_array_equal(together.rgb[plate_alone.mask], plate_alone.rgb[plate_alone.mask])
    np.testing.assert_array_equal(together.rgb[box_alone.mask], box_alone.rgb[box_alone.mask])
    # both checker colours show on the plate: the texture tiles, it is not one stretched quadrant
    reds = (plate_alone.rgb[..., 0] > 120) & (plate_alone.rgb[..., 1] < 100) & plate_alone.mask
    greens = (plate_alone.rgb[..., 1] > 100) & (plate_alone.rgb[..., 0] < 100) & plate_alone.mask
    assert reds.sum() > 50 and greens.sum() > 50
    # what the loader did before: one mesh with the textures re-packed into one atlas
    flattened = trimesh.util.concatenate([plate.copy(), box.copy()])
    (flat,) = renderer.render(flattened, [camera], DEFAULT_LIGHTING)
    assert np.abs(flat.rgb[plate_alone.mask].astype(int) - plate_alone.rgb[plate_alone.mask]).mean() > 10
