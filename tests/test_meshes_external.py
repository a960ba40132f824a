"""User mesh sets: folders and manifests with good and deliberately broken files."""
import csv
import logging

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.meshsets.loading import MeshSetError, load_normalized_mesh
from pipeline.meshsets.sources import build_index
from pipeline.params import MeshesConfig


def _write_textured_obj(folder):
    """A quad-textured box exported as OBJ + MTL + PNG, the way real downloads arrive."""
    folder.mkdir(parents=True)
    mesh = trimesh.creation.box(extents=[2.0, 1.0, 0.5])
    uv = np.random.default_rng(0).random((len(mesh.vertices), 2))
    texture = Image.fromarray((np.random.default_rng(1).random((16, 16, 3)) * 255).astype(np.uint8))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    obj, files = trimesh.exchange.obj.export_obj(mesh, return_texture=True, mtl_name="material.mtl")
    (folder / "model.obj").write_text(obj)
    for name, data in files.items():
        (folder / name).write_bytes(data)


@pytest.fixture
def mesh_folder(tmp_path):
    root = tmp_path / "set"
    for name in ("mug", "chair", "lamp", "shapenetlike"):
        (root / name).mkdir(parents=True)
    trimesh.creation.box(extents=[3, 1, 1]).apply_translation([5, 5, 5]).export(root / "mug" / "box.obj")
    trimesh.creation.cylinder(radius=0.5, height=2).export(root / "mug" / "cyl.ply")
    trimesh.creation.icosphere().export(root / "chair" / "ball.glb")
    trimesh.creation.cone(radius=1, height=2).export(root / "chair" / "cone.stl")
    trimesh.creation.capsule().export(root / "lamp" / "capsule.off")
    _write_textured_obj(root / "lamp" / "textured")
    shapenet = root / "shapenetlike" / "1a2b3c" / "models"
    shapenet.mkdir(parents=True)
    trimesh.creation.box().export(shapenet / "model_normalized.obj")
    # broken inputs
    (root / "mug" / "empty.obj").write_text("")
    (root / "mug" / "nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (root / "chair" / "garbage.glb").write_bytes(np.random.default_rng(2).bytes(4096))
    (root / "chair" / "notes.docx").write_bytes(b"not a mesh")
    trimesh.PointCloud(np.random.default_rng(3).random((50, 3))).export(root / "lamp" / "points.ply")
    (root / "lamp" / "flat.obj").write_text("v 1 1 1\nv 1 1 1\nv 1 1 1\nf 1 2 3\n")
    (root / "lamp" / "huge.obj").write_bytes(b"#" * 3_000_000)
    return root


def _index(root, tmp_path, **overrides):
    config = MeshesConfig(source=str(root), max_file_mb=2.0, **overrides)
    return {r["object_id"]: r for r in build_index(config, tmp_path / "out").to_pylist()}


def test_folder_index_accepts_good_and_rejects_broken_files(mesh_folder, tmp_path, caplog):
    with caplog.at_level(logging.INFO):
        rows = _index(mesh_folder, tmp_path)
    ok = {i for i, r in rows.items() if r["status"] == "ok"}
    assert ok == {"mug_box", "mug_cyl", "chair_ball", "chair_cone", "lamp_capsule", "lamp_textured",
                  "shapenetlike_1a2b3c"}
    reasons = {i: r["reason"] for i, r in rows.items() if r["status"] == "rejected"}
    assert "empty" in reasons["mug_empty"]
    assert "NaN" in reasons["mug_nan"]
    assert reasons["chair_garbage"].startswith(("unreadable", "empty", "point cloud"))
    assert "unsupported file type '.docx'" in reasons["chair_notes"]
    assert "point cloud" in reasons["lamp_points"]
    assert "zero extent" in reasons["lamp_flat"]
    assert "meshes.max_file_mb" in reasons["lamp_huge"]
    assert "7 of 14 objects rejected" in caplog.text
    assert rows["shapenetlike_1a2b3c"]["source_path"].endswith("models/model_normalized.obj")


def test_external_meshes_normalise_by_their_transform(mesh_folder, tmp_path):
    rows = _index(mesh_folder, tmp_path)
    for object_id in ("mug_box", "lamp_textured", "chair_cone"):
        row = rows[object_id]
        mesh = load_normalized_mesh(row["mesh_path"], row["transform"])
        lo, hi = mesh.bounds
        assert np.allclose((lo + hi) / 2, 0, atol=1e-9)
        assert np.isclose(np.max(hi - lo), 1.0)
        assert np.allclose(sorted(hi - lo), sorted([row["extent_x"], row["extent_y"], row["extent_z"]]))
    assert rows["mug_box"]["mesh_path"] == rows["mug_box"]["source_path"]  # referenced in place
    textured = load_normalized_mesh(rows["lamp_textured"]["mesh_path"], rows["lamp_textured"]["transform"])
    assert textured.visual.kind == "texture" and textured.visual.material.image is not None


def test_sha256_and_counts(mesh_folder, tmp_path):
    import hashlib
    rows = _index(mesh_folder, tmp_path)
    row = rows["chair_ball"]
    assert row["sha256"] == hashlib.sha256((mesh_folder / "chair" / "ball.glb").read_bytes()).hexdigest()
    assert row["n_faces"] == len(trimesh.creation.icosphere().faces)


def test_manifest_source(mesh_folder, tmp_path):
    manifest = tmp_path / "objects.csv"
    with manifest.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["object_id", "category", "path"])
        writer.writerow(["a1", "mugs", "set/mug/box.obj"])
        writer.writerow(["b1", "balls", str(mesh_folder / "chair" / "ball.glb")])
        writer.writerow(["b2", "balls", "set/missing.obj"])
    rows = _index(manifest, tmp_path)
    assert rows["a1"]["status"] == "ok" and rows["a1"]["category"] == "mugs"
    assert rows["b1"]["status"] == "ok"
    assert rows["b2"]["status"] == "rejected" and "no mesh file" in rows["b2"]["reason"]


def test_manifest_with_wrong_columns_names_the_file(tmp_path):
    manifest = tmp_path / "bad.csv"
    manifest.write_text("id,cat,file\n1,a,x.obj\n")
    with pytest.raises(MeshSetError, match=r"bad\.csv.*object_id"):
        _index(manifest, tmp_path)


def test_missing_source_is_an_error(tmp_path):
    with pytest.raises(MeshSetError, match="does not exist"):
        _index(tmp_path / "nowhere", tmp_path)


def test_fewer_than_two_usable_categories_is_an_error(tmp_path):
    root = tmp_path / "one"
    (root / "mug").mkdir(parents=True)
    (root / "chair").mkdir(parents=True)
    trimesh.creation.box().export(root / "mug" / "a.obj")
    (root / "chair" / "broken.obj").write_text("")
    with pytest.raises(MeshSetError, match="1 usable categories"):
        _index(root, tmp_path)


def test_max_faces_rejects_heavy_meshes(mesh_folder, tmp_path):
    rows = _index(mesh_folder, tmp_path, max_faces=100)
    assert rows["chair_ball"]["status"] == "rejected" and "max_faces" in rows["chair_ball"]["reason"]
    assert rows["mug_box"]["status"] == "ok"
