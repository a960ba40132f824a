"""Zero123 views_release import: a round trip through the project's own renders, bad folders
as named rejects, resuming after kill -9, and the index/backend contract."""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from dataclasses import replace

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401 - pa.compute
import pytest
import yaml

from pipeline.meshsets.index import INDEX_SCHEMA, read_index, write_index
from pipeline.meshsets.sources import build_index, discover
from pipeline.meshsets.loading import MeshSetError
from pipeline.pairs.packing import pack
from pipeline.params import MeshesConfig, PackConfig, SplitConfig
from pipeline.meshsets.splits import make_split, write_split
from pipeline.files import sha256_file
from pipeline.rendering.run import render_index
from pipeline.rendering.views import decode_mask, decode_rgb, read_views
from pipeline.formats.views_release import BLENDER_TO_OPENCV, ViewsReleaseError, check_index_backend, export_views_release, index_rows
from render import RenderConfig
from render.camera import look_at

ROOT = Path(__file__).resolve().parents[1]
CATEGORIES = ["car", "chair", "lamp", "mug"]
RENDER = RenderConfig(image_size=64, views_per_object=8, workers=1, save_depth=False)  # Zero123 renders have no depth
IMPORT = RenderConfig(backend="views_release", workers=1)
PACK = PackConfig(train_pairs_per_object=6, eval_pairs_per_object=4, min_mask_px=10)
SPLIT = SplitConfig(test_categories=("lamp",), val_fraction=0.5)


def imported_index(root: Path, lvis: Path, **meshes) -> list[dict]:
    config = MeshesConfig(source=str(root), lvis_annotations=str(lvis), objects_per_category=1000, **meshes)
    return pa.Table.from_pylist(index_rows(config), schema=INDEX_SCHEMA).to_pylist()


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    """Procedural objects rendered by pyrender, exported as views_release, imported back."""
    base = tmp_path_factory.mktemp("views_release")
    mesh_rows = build_index(MeshesConfig(objects_per_category=2, categories=tuple(CATEGORIES)),
                            base / "meshes").to_pylist()
    original = base / "views"
    render_summary, _ = render_index(mesh_rows, RENDER, original, progress=False)
    assert render_summary.rendered == 8
    root, lvis = base / "views_release", base / "lvis-annotations.json"
    export_views_release(original, root, lvis)
    rows = imported_index(root, lvis)
    imported = base / "imported"
    summary, manifest = render_index(rows, IMPORT, imported, progress=False)
    return {"base": base, "mesh_rows": mesh_rows, "original": original, "root": root, "lvis": lvis,
            "rows": rows, "imported": imported, "summary": summary, "manifest": manifest}


def test_export_is_the_blender_convention(round_trip):
    """The exported matrix is world to a camera with y up and -z forward, as Zero123's files."""
    record = read_views(round_trip["original"]).slice(0, 1).to_pylist()[0]
    folder = round_trip["root"] / record["object_id"]
    matrix = np.load(folder / f"{record['view']:03d}.npy")
    assert matrix.shape == (3, 4) and matrix.dtype == np.float32
    position = np.array(record["cam_pos"])
    R_blender = matrix[:, :3].astype(np.float64)
    forward = -position / np.linalg.norm(position)
    np.testing.assert_allclose(R_blender[2], -forward, atol=1e-6)  # Blender cameras look down -z
    np.testing.assert_allclose(R_blender[1], -look_at(position)[1], atol=1e-6)  # +y is up in the image
    np.testing.assert_allclose(-R_blender.T @ matrix[:, 3], position, atol=1e-5)
    png = cv2.imread(str(folder / f"{record['view']:03d}.png"), cv2.IMREAD_UNCHANGED)
    assert png.shape == (64, 64, 4)


def test_round_trip_rotations_masks_and_pixels(round_trip):
    summary, manifest = round_trip["summary"], round_trip["manifest"]
    assert summary.rendered == 8 and summary.rejected == 0 and manifest["complete"]
    assert manifest["backend"] == "views_release" and manifest["rows"] == 64
    original = read_views(round_trip["original"]).to_pylist()
    imported = read_views(round_trip["imported"]).to_pylist()
    assert [(r["object_id"], r["view"]) for r in imported] == [(r["object_id"], r["view"]) for r in original]
    worst = 0.0
    for a, b in zip(original, imported):
        assert (b["category"], b["image_size"], b["mask_area"]) == (a["category"], a["image_size"], a["mask_area"])
        worst = max(worst, float(np.abs(np.subtract(a["R"], b["R"])).max()))
        np.testing.assert_allclose(b["K"], a["K"], atol=1e-12)
        np.testing.assert_allclose(b["cam_pos"], a["cam_pos"], atol=1e-5)
        np.testing.assert_array_equal(decode_mask(b["mask_png"]), decode_mask(a["mask_png"]))
        np.testing.assert_array_equal(decode_rgb(b["rgb_png"]), decode_rgb(a["rgb_png"]))
        R = np.array(b["R"]).reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert worst <= 1e-6, worst


def test_pairs_packed_from_the_import_equal_the_originals(round_trip):
    base = round_trip["base"]
    packed = {}
    for name, views, rows in (("original", round_trip["original"], round_trip["mesh_rows"]),
                              ("imported", round_trip["imported"], round_trip["rows"])):
        split = base / f"split-{name}.json"
        write_split(make_split(rows, SPLIT), split)
        packed[name] = pack(views, split, PACK, base / f"shards-{name}")
    for split_name in ("train", "val", "test"):
        a, b = packed["original"][split_name], packed["imported"][split_name]
        assert a["objects"] == b["objects"] and a["counts"] == b["counts"] and a["counts"]["pairs"] > 0
        for sa, sb in zip(a["shards"], b["shards"]):
            pairs_a, pairs_b = (_table(base / f"shards-{n}" / split_name / s["pairs"]["file"])
                                for n, s in (("original", sa), ("imported", sb)))
            for column in pairs_a.column_names:
                if column in ("dR", "angle_deg"):
                    np.testing.assert_allclose(np.array(pairs_b[column].to_pylist()),
                                               np.array(pairs_a[column].to_pylist()), atol=1e-5)
                else:
                    assert pairs_b[column].to_pylist() == pairs_a[column].to_pylist(), column
            views_a, views_b = (_table(base / f"shards-{n}" / split_name / s["views"]["file"])
                                for n, s in (("original", sa), ("imported", sb)))
            for column in ("object_id", "view", "x0", "y0", "rgba", "mask_area", "outline"):
                assert views_b[column].to_pylist() == views_a[column].to_pylist(), column


def _table(path: Path) -> pa.Table:
    with pa.memory_map(str(path), "r") as source:
        return pa.ipc.open_file(source).read_all()


def test_rerun_imports_nothing_and_an_edited_folder_again(round_trip, tmp_path):
    out = tmp_path / "imported"
    render_index(round_trip["rows"], IMPORT, out, progress=False)
    again, manifest = render_index(round_trip["rows"], IMPORT, out, progress=False)
    assert again.rendered == 0 and again.skipped == 8
    assert manifest == round_trip["manifest"]
    # an edited folder gets a new digest in the index and is the only one imported again
    copy = tmp_path / "root"
    shutil.copytree(round_trip["root"], copy)
    victim = sorted(p for p in copy.iterdir())[0]
    cv2.imwrite(str(victim / "000.png"), np.zeros((64, 64, 4), np.uint8))
    rows = imported_index(copy, round_trip["lvis"])
    summary, _ = render_index(rows, IMPORT, out, progress=False)
    assert summary.rendered == 1 and summary.skipped == 7


def test_index_backend_contract(round_trip):
    with pytest.raises(ViewsReleaseError, match="set render.backend: views_release"):
        check_index_backend(round_trip["rows"], RENDER)
    with pytest.raises(ViewsReleaseError, match="meshes.lvis_annotations"):
        check_index_backend(round_trip["mesh_rows"], IMPORT)
    check_index_backend(round_trip["rows"], IMPORT)
    with pytest.raises(ViewsReleaseError, match="set render.executor: pool"):
        check_index_backend(round_trip["rows"], RenderConfig(backend="views_release", executor="ray"))
    with pytest.raises(MeshSetError, match="looks like a Zero123 views_release root"):
        discover(str(round_trip["root"]))


# --- bad folders ---------------------------------------------------------------------------

def write_view(folder: Path, number: int, size: int = 32, R=None, alpha: bool = True, stray: bool = False) -> None:
    """One synthetic Zero123 view: a disc on transparent black (``stray``: transparent grey) and a Blender [R | t]."""
    folder.mkdir(parents=True, exist_ok=True)
    image = np.zeros((size, size, 4), np.uint8)
    if stray:
        image[..., :3] = 90
    cv2.circle(image, (size // 2, size // 2), size // 3, (40 + 20 * number, 120, 200, 255), -1)
    cv2.imwrite(str(folder / f"{number:03d}.png"), image if alpha else image[..., :3])
    position = np.array([np.cos(number), np.sin(number), 0.5]) * 2.0
    R_cv = look_at(position)
    R_b = BLENDER_TO_OPENCV @ R_cv if R is None else R
    np.save(folder / f"{number:03d}.npy", np.hstack([R_b, (-R_b @ position)[:, None]]).astype(np.float32))


def write_object(root: Path, uid: str, views: int = 3, **kwargs) -> Path:
    for number in range(views):
        write_view(root / uid, number, **kwargs)
    return root / uid


@pytest.fixture
def bad_root(tmp_path):
    root = tmp_path / "views_release"
    for uid in ("good_a", "good_b", "no_npy", "bad_png", "no_alpha", "not_rotation", "not_in_lvis"):
        write_object(root, uid)
    (root / "no_npy" / "001.npy").unlink()
    (root / "bad_png" / "002.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    write_view(root / "no_alpha", 1, alpha=False)
    write_view(root / "not_rotation", 2, R=np.diag([1.0, 1.0, 0.5]))
    write_view(root / "good_b", 0, stray=True)
    lvis = tmp_path / "lvis-annotations.json"
    lvis.write_text(json.dumps({"box": ["good_a", "no_npy", "bad_png", "lost_on_disk"],
                                "ball": ["good_b", "no_alpha", "not_rotation"]}))
    return root, lvis


def test_bad_folders_are_named_rejects_with_their_reasons(bad_root, tmp_path, caplog):
    root, lvis = bad_root
    with caplog.at_level(logging.INFO):
        rows = imported_index(root, lvis)
    log = caplog.text
    assert "1 local uids are not in the LVIS annotations and are skipped" in log
    assert "1 annotated uids of the chosen categories are not on disk" in log
    assert sorted(r["object_id"] for r in rows) == ["bad_png", "good_a", "good_b", "no_alpha", "no_npy",
                                                    "not_rotation"]
    out = tmp_path / "views"
    summary, manifest = render_index(rows, IMPORT, out, progress=False)
    assert (summary.rendered, summary.rejected) == (2, 4)
    assert manifest["rendered"] == 2 and manifest["rejected"] == 4 and manifest["complete"]
    reasons = {r["object_id"]: r["reason"] for r in json.loads((out / "rejects.json").read_text())}
    assert reasons["no_npy"] == "001.npy missing"
    assert reasons["bad_png"] == "002.png: does not decode as an image"
    assert reasons["no_alpha"].startswith("001.png: no alpha channel (3 channels")
    assert reasons["not_rotation"].startswith("002.npy: not a rotation (det 0.5000")
    table = read_views(out)
    assert sorted(set(table.column("object_id").to_pylist())) == ["good_a", "good_b"]
    assert table.column("image_size").to_pylist() == [32] * 6
    stray = table.filter(pa.compute.equal(table["object_id"], "good_b")).to_pylist()[0]
    rgb, mask = decode_rgb(stray["rgb_png"]), decode_mask(stray["mask_png"])
    assert mask.sum() == stray["mask_area"] > 0 and not rgb[~mask].any() and rgb[mask].any()  # black background
    # the rejects stick: a rerun neither retries them nor imports anything
    again, _ = render_index(rows, IMPORT, out, progress=False)
    assert again.rendered == 0 and again.rejected == 0 and again.skipped == 6


def test_unknown_category_and_missing_lvis_file_are_errors(bad_root, tmp_path):
    root, lvis = bad_root
    with pytest.raises(MeshSetError, match="kettle are not in the LVIS annotations"):
        build_index(MeshesConfig(source=str(root), lvis_annotations=str(lvis), categories=("kettle",)), tmp_path)
    with pytest.raises(MeshSetError, match="LVIS annotation file not found"):
        build_index(MeshesConfig(source=str(root), lvis_annotations=str(tmp_path / "nope.json")), tmp_path)


def test_categories_and_objects_per_category_choose_uids(tmp_path):
    root = tmp_path / "root"
    uids = {c: [f"{c}{i:02d}" for i in range(6)] for c in ("ant", "bee", "cow")}
    for members in uids.values():
        for uid in members:
            write_object(root, uid, views=1)
    lvis = tmp_path / "lvis.json"
    lvis.write_text(json.dumps(uids))
    rows = imported_index(root, lvis)
    assert len(rows) == 18
    config = dict(source=str(root), lvis_annotations=str(lvis), categories=("ant", "cow"), objects_per_category=2)
    picked = [(r["category"], r["object_id"]) for r in index_rows(MeshesConfig(**config))]
    assert [c for c, _ in picked] == ["ant", "ant", "cow", "cow"]
    assert picked == [(r["category"], r["object_id"]) for r in index_rows(MeshesConfig(**config))]
    others = {tuple((r["category"], r["object_id"]) for r in index_rows(MeshesConfig(**config, seed=s)))
              for s in range(1, 6)}
    assert len(others | {tuple(picked)}) > 1  # the seed decides


# --- kill -9 -------------------------------------------------------------------------------

@pytest.mark.slow
def test_resume_after_kill_imports_only_missing_folders(tmp_path):
    root = tmp_path / "root"
    uids = [f"obj{i:03d}" for i in range(60)]
    for uid in uids:
        write_object(root, uid, views=12, size=256)
    lvis = tmp_path / "lvis.json"
    lvis.write_text(json.dumps({"a": uids[::2], "b": uids[1::2]}))
    index = tmp_path / "index.parquet"
    write_index(pa.Table.from_pylist(imported_index(root, lvis), schema=INDEX_SCHEMA), index)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"render": {"backend": "views_release", "workers": 1}}))
    reference = tmp_path / "reference"
    render_index(read_index(index), IMPORT, reference, progress=False)
    out = tmp_path / "killed"
    command = [sys.executable, "-m", "pipeline.stages.render", "--params", str(params), "--index", str(index),
               "--out", str(out)]
    process = subprocess.Popen(command, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT)},
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while len(list(out.glob("views-*.arrow"))) < 3 and time.monotonic() < deadline:
            time.sleep(0.002)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    time.sleep(0.3)
    done = {p.name: sha256_file(p) for p in out.glob("views-*.arrow")}
    assert 3 <= len(done) < 60, "kill came too late to test resuming"
    for name, digest in done.items():  # whatever exists is complete and identical to an uninterrupted run
        assert digest == sha256_file(reference / name)
    summary, manifest = render_index(read_index(index), IMPORT, out, progress=False)
    assert summary.rendered == 60 - len(done) and summary.skipped == len(done)
    assert {p.name: sha256_file(p) for p in out.glob("views-*.arrow")} == \
        {p.name: sha256_file(p) for p in reference.glob("views-*.arrow")}
    assert manifest == json.loads((reference / "manifest.json").read_text())
    assert not list(out.glob(".*tmp*"))


def test_imported_renders_get_depth_from_the_mesh_beside_them(tmp_path):
    """Objaverse ships each object's .glb beside Zero123's renders: the import draws its depth at every stored
    pose, so training on them gets the same surface-point targets as on the project's renders."""
    from tests.synthetic_views import decode_depth_png as decode_depth

    mesh_rows = build_index(MeshesConfig(objects_per_category=1, categories=("mug", "chair")),
                            tmp_path / "meshes").to_pylist()
    original = tmp_path / "views"
    render_index(mesh_rows, replace(RENDER, save_depth=True), original, progress=False)
    root, lvis = tmp_path / "views_release", tmp_path / "lvis.json"
    export_views_release(original, root, lvis)
    by_id = {r["object_id"]: r for r in mesh_rows}
    shutil.copy(by_id["mug_0000"]["mesh_path"], root / "mug_0000" / "mug_0000.glb")
    shutil.copy(by_id["mug_0000"]["mesh_path"], root / "chair_0000" / "chair_0000.glb")  # the wrong object
    imported = tmp_path / "imported"
    summary, _ = render_index(imported_index(root, lvis), IMPORT, imported, progress=False)
    assert summary.rendered == 2
    before = {(r["object_id"], r["view"]): r for r in read_views(original).to_pylist()}
    after = read_views(imported).to_pylist()
    mug = [r for r in after if r["object_id"] == "mug_0000"]
    assert len(mug) == 8 and all(r["depth_png"] is not None for r in mug)
    for record in mug:
        depth, reference = decode_depth(record["depth_png"]), decode_depth(before[("mug_0000", record["view"])]["depth_png"])
        mask = decode_mask(record["mask_png"])
        assert np.abs(depth - reference)[mask].max() <= 2e-3  # within 2 mm of the render's own depth
        assert (depth[~mask] == 0).all()
    # a mesh whose silhouettes do not match the renders gives no depth rather than a wrong one
    assert all(r["depth_png"] is None for r in after if r["object_id"] == "chair_0000")
