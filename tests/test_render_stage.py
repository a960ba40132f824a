"""The render stage on a tiny index built from trimesh primitives: outputs, rejects,
determinism, --part merge, resume after kill -9, and a worker crash."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import trimesh
import yaml

from pipeline.meshsets.index import INDEX_SCHEMA
from pipeline.params import load_params
from pipeline.files import sha256_file
from pipeline.rendering.run import publish_views, render_index
from pipeline.rendering.units import parse_part, select_part
from pipeline.rendering.views import VIEW_SCHEMA, decode_mask, decode_rgb, read_views

ROOT = Path(__file__).resolve().parents[1]
RENDER = {"image_size": 64, "views_per_object": 8, "workers": 1, "seed": 3, "save_depth": False}


def _coloured(mesh: trimesh.Trimesh, rgb) -> trimesh.Trimesh:
    mesh.visual.vertex_colors = np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8)
    return mesh


def _normalised(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(1.0 / mesh.extents.max())
    return mesh


def build_index(folder: Path) -> Path:
    """8 good objects, one file that is not a mesh, one mesh shrunk below a pixel."""
    folder.mkdir(parents=True, exist_ok=True)
    makers = [
        lambda: trimesh.creation.box(extents=(1.0, 0.4, 0.2)),
        lambda: trimesh.creation.icosphere(subdivisions=2),
        lambda: trimesh.creation.cylinder(radius=0.2, height=1.0),
        lambda: trimesh.creation.cone(radius=0.4, height=1.0),
        lambda: trimesh.creation.capsule(height=0.8, radius=0.2),
        lambda: trimesh.creation.annulus(r_min=0.2, r_max=0.5, height=0.3),
        lambda: trimesh.creation.box(extents=(0.3, 1.0, 0.6)),
        lambda: trimesh.creation.torus(major_radius=0.4, minor_radius=0.1),
    ]
    rows = []

    def row(object_id, category, path, transform=np.eye(4)):
        data = Path(path).read_bytes()
        import hashlib
        rows.append({"object_id": object_id, "category": category, "source_path": str(path), "mesh_path": str(path),
                     "sha256": hashlib.sha256(data).hexdigest(), "n_vertices": 1, "n_faces": 1, "extent_x": 1.0,
                     "extent_y": 1.0, "extent_z": 1.0, "transform": transform.reshape(-1).tolist(),
                     "status": "ok", "reason": ""})

    rng = np.random.default_rng(0)
    for i, make in enumerate(makers):
        mesh = _coloured(_normalised(make()), rng.integers(40, 255, 3))
        path = folder / f"shape_{i:02d}.glb"
        path.write_bytes(mesh.export(file_type="glb"))
        row(f"shape_{i:02d}", "cat_a" if i % 2 else "cat_b", path)
    broken = folder / "broken.glb"
    broken.write_bytes(b"glTF this is not a mesh")
    row("zz_broken", "cat_a", broken)
    speck = np.diag([1e-5, 1e-5, 1e-5, 1.0])  # too small to cover any pixel centre
    row("zz_speck", "cat_b", folder / "shape_00.glb", speck)
    rows.append({**rows[0], "object_id": "zz_index_rejected", "status": "rejected", "reason": "test"})
    path = folder / "index.parquet"
    pq.write_table(pa.Table.from_pylist(rows, schema=INDEX_SCHEMA), path)
    return path


def write_params(path: Path, **render) -> Path:
    path.write_text(yaml.safe_dump({"render": {**RENDER, **render}}))
    return path


def index_rows(index: Path) -> list[dict]:
    return pq.read_table(index).to_pylist()


def shard_digests(out: Path) -> dict[str, str]:
    return {p.name: sha256_file(p) for p in sorted(out.glob("views-*.arrow"))}


def stage_command(params: Path, index: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.stages.render", "--params", str(params), "--index", str(index),
            "--out", str(out), *extra]


def stage_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYOPENGL_PLATFORM": "egl"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The index, params and one uninterrupted reference run."""
    base = tmp_path_factory.mktemp("render_stage")
    index = build_index(base / "meshes")
    params = write_params(base / "params.yaml")
    config = load_params(params).render
    reference = base / "reference"
    summary, manifest = render_index(index_rows(index), config, reference, progress=False)
    return {"base": base, "index": index, "params": params, "config": config, "reference": reference,
            "summary": summary, "manifest": manifest}


def test_outputs_follow_the_view_format(tiny):
    manifest, out = tiny["manifest"], tiny["reference"]
    assert tiny["summary"].rendered == 8 and manifest["rendered"] == 8
    assert manifest["complete"] and manifest["objects"] == 10 and manifest["rows"] == 64
    for shard in manifest["shards"]:
        assert sha256_file(out / shard["path"]) == shard["sha256"]
    table = read_views(out)
    assert table.schema.equals(VIEW_SCHEMA)
    assert table.num_rows == 64
    for record in table.slice(0, 8).to_pylist():
        rgb, mask = decode_rgb(record["rgb_png"]), decode_mask(record["mask_png"])
        assert rgb.shape == (64, 64, 3) and mask.shape == (64, 64)
        assert record["mask_area"] == mask.sum() > 0
        R = np.array(record["R"]).reshape(3, 3)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert 1.5 <= np.linalg.norm(record["cam_pos"]) <= 2.2
        assert record["depth_png"] is None
        assert not rgb[~mask].any() or rgb[~mask].max() < 255  # black background, colour only at edges


def test_broken_and_empty_meshes_are_rejected_with_reasons(tiny):
    rejects = {r["object_id"]: r["reason"] for r in json.loads((tiny["reference"] / "rejects.json").read_text())}
    assert set(rejects) == {"zz_broken", "zz_speck"}
    assert rejects["zz_speck"] == "empty mask in all 8 views"
    assert rejects["zz_broken"]  # the loader's exception, named
    assert "zz_index_rejected" not in rejects  # rejected by the index, never attempted


def test_same_inputs_byte_identical_shards(tiny, tmp_path):
    summary, manifest = render_index(index_rows(tiny["index"]), tiny["config"], tmp_path / "again", workers=2,
                                     progress=False)
    assert shard_digests(tmp_path / "again") == shard_digests(tiny["reference"])
    assert manifest == tiny["manifest"]


def test_parts_merge_into_the_full_output(tiny, tmp_path):
    rows = index_rows(tiny["index"])
    for i in range(3):
        render_index(rows, tiny["config"], tmp_path / f"part{i}", part=(i, 3), progress=False)
    merged = tmp_path / "merged"
    merged.mkdir()
    for i in range(3):
        shutil.copytree(tmp_path / f"part{i}", merged, dirs_exist_ok=True)
    summary, manifest = render_index(rows, tiny["config"], merged, progress=False)
    assert summary.rendered == 0 and summary.rejected == 0 and summary.skipped == 10
    assert shard_digests(merged) == shard_digests(tiny["reference"])
    assert manifest == tiny["manifest"]


def test_part_arguments():
    assert parse_part("1/4") == (1, 4)
    for bad in ("4/4", "-1/2", "1", "a/b"):
        with pytest.raises(ValueError, match="--part"):
            parse_part(bad)
    items = list(range(10))
    parts = [select_part(items, (i, 3)) for i in range(3)]
    assert sorted(sum(parts, [])) == items and parts[1] == [1, 4, 7]


def _wait_for(predicate, timeout: float = 60.0, step: float = 0.002) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(step)
    return False


@pytest.mark.slow
def test_resume_after_kill_renders_only_missing_objects(tiny, tmp_path):
    out = tmp_path / "killed"
    process = subprocess.Popen(stage_command(tiny["params"], tiny["index"], out), cwd=tmp_path, env=stage_env(),
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert _wait_for(lambda: len(list(out.glob("views-*.arrow"))) >= 2), "stage never wrote a shard"
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    time.sleep(0.5)  # let an orphaned worker finish or die
    done_before = set(shard_digests(out))
    assert 2 <= len(done_before) < 8, "kill came too late to test resuming"
    for name, digest in shard_digests(out).items():  # whatever exists is complete and correct
        assert digest == shard_digests(tiny["reference"])[name]
    summary, manifest = render_index(index_rows(tiny["index"]), tiny["config"], out, progress=False)
    rejected_before = 2 - summary.rejected
    assert summary.rendered == 8 - len(done_before)
    assert summary.skipped == len(done_before) + rejected_before
    assert shard_digests(out) == shard_digests(tiny["reference"])
    assert manifest == tiny["manifest"]
    assert not list(out.glob(".*tmp*")) and not list((out / "rejects").glob(".*tmp*"))


def _render_workers(pid: int) -> list[int]:
    children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    workers = []
    for child in children:
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if "spawn_main" in cmdline:
            workers.append(int(child))
    return workers


@pytest.mark.slow
def test_worker_crash_is_reported_with_its_object_and_retried(tiny, tmp_path):
    out = tmp_path / "crash"
    process = subprocess.Popen(stage_command(tiny["params"], tiny["index"], out), cwd=tmp_path, env=stage_env(),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert _wait_for(lambda: len(list(out.glob("views-*.arrow"))) >= 1 and _render_workers(process.pid)), \
        "no worker rendering"
    for pid in _render_workers(process.pid):
        os.kill(pid, signal.SIGKILL)
    output, _ = process.communicate(timeout=120)
    assert process.returncode == 0, output
    crash = [line for line in output.splitlines() if "worker crashed (exit code -9) while rendering" in line]
    assert crash, output
    assert crash[0].split("WARNING ")[1].split(":")[0] in {f"shape_{i:02d}" for i in range(8)} | {
        "zz_broken", "zz_speck"}
    assert shard_digests(out) == shard_digests(tiny["reference"])  # retried, same pixels


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["workbench", "cycles"])
def test_blender_stage_is_deterministic(tiny, tmp_path, engine):
    params = write_params(tmp_path / "params.yaml", backend="blender", image_size=32, views_per_object=2,
                          blender={"engine": engine, "samples": 4})
    config = load_params(params).render
    rows = [r for r in index_rows(tiny["index"]) if r["object_id"] in ("shape_00", "shape_03")]
    first, _ = render_index(rows, config, tmp_path / "a", progress=False)
    render_index(rows, config, tmp_path / "b", progress=False)
    assert first.rendered == 2
    assert shard_digests(tmp_path / "a") == shard_digests(tmp_path / "b")


def test_depth_png_round_trip_in_millimetres():
    from pipeline.rendering.tasks import ObjectTask
    from pipeline.rendering.views import encode_views
    from tests.synthetic_views import decode_depth_png as decode_depth
    from render import RenderConfig, View, make_camera

    config = RenderConfig(image_size=16, save_depth=True)
    depth = np.zeros((16, 16), np.float32)
    depth[4:12, 4:12] = np.linspace(1.2, 2.6, 64, dtype=np.float32).reshape(8, 8)
    view = View(rgb=np.zeros((16, 16, 3), np.uint8), mask=depth > 0, depth=depth)
    task = ObjectTask("o", "c", "m.glb", tuple(np.eye(4).reshape(-1)), "", "key")
    table = encode_views(task, [make_camera(np.array([0.0, -2.0, 0.0]), 16, 49.1)], [view], config)
    decoded = decode_depth(table.column("depth_png")[0].as_py())
    np.testing.assert_allclose(decoded, depth, atol=0.0005 + 1e-7)
    assert table.column("mask_area")[0].as_py() == 64


def test_contact_sheet_shows_views_beside_masks(tiny, tmp_path):
    import cv2

    from pipeline.rendering.views import contact_sheet_from_views

    path = contact_sheet_from_views(tiny["reference"], tmp_path / "sheet.png", objects=3, views=2)
    sheet = cv2.imread(str(path))
    assert sheet is not None and sheet.shape[0] > 3 * 128 and sheet.shape[1] > 4 * 128


def test_the_pool_keeps_its_import_path_and_signature():
    import inspect

    from pipeline.rendering import executors
    from pipeline.rendering.executors import run_pool

    assert run_pool is executors.run_pool
    assert list(inspect.signature(run_pool).parameters) == ["tasks", "config", "out_dir", "workers", "progress",
                                                            "max_crashes"]


def test_publish_views_links_exactly_the_current_set(tiny, tmp_path):
    """The stage's --out as DVC sees it: the work folder's current shards, rejects and manifest."""
    work = tmp_path / "work"
    shutil.copytree(tiny["reference"], work)
    (work / "views-gone.arrow").write_bytes(b"a shard of an object no longer in the index")
    out = tmp_path / "views"
    (out / "rejects").mkdir(parents=True)
    (out / "views-stale.arrow").write_bytes(b"left from an older run")
    publish_views(work, out, tiny["manifest"])
    assert shard_digests(out) == shard_digests(tiny["reference"])
    assert json.loads((out / "manifest.json").read_text()) == tiny["manifest"]
    assert sorted(p.name for p in (out / "rejects").iterdir()) == sorted(
        p.name for p in (tiny["reference"] / "rejects").iterdir())
    shard = out / tiny["manifest"]["shards"][0]["path"]
    assert shard.stat().st_ino == (work / shard.name).stat().st_ino  # a link, not a copy
    assert sorted(p.name for p in tmp_path.iterdir()) == ["views", "work"]  # no staging folder left


def _split_of(index: Path, path: Path) -> set[str]:
    """A split of the tiny index: cat_a unseen, one training object of cat_b, the rest in no split."""
    from pipeline.params import SplitConfig
    from pipeline.meshsets.splits import make_split, write_split
    document = make_split(index_rows(index), SplitConfig(test_categories=["cat_a"], val_fraction=0.0,
                                                         train_objects_per_category=1))
    write_split(document, path)
    return {o for s in document["splits"].values() for o in s["objects"]}


def test_with_a_split_only_its_objects_are_rendered_and_the_others_kept(tiny, tmp_path):
    wanted = _split_of(tiny["index"], tmp_path / "split.json")
    rendered = {s["object_id"] for s in tiny["manifest"]["shards"]}
    assert rendered & wanted and rendered - wanted  # some usable objects are in no split
    drop_wanted, drop_unwanted = sorted(rendered & wanted)[0], sorted(rendered - wanted)[0]
    work, out = tmp_path / "work", tmp_path / "views"
    shutil.copytree(tiny["reference"], work)  # every object of the index rendered once, but for two:
    for object_id in (drop_wanted, drop_unwanted):
        (work / f"views-{object_id}.arrow").unlink()
    result = subprocess.run(stage_command(tiny["params"], tiny["index"], out, "--work", str(work),
                                          "--split", str(tmp_path / "split.json")),
                            env=stage_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "render: 1 objects" in result.stdout  # the split's missing one, not the other
    manifest = json.loads((out / "manifest.json").read_text())
    listed = {s["object_id"] for s in manifest["shards"]} | {r["object_id"] for r in
                                                              json.loads((out / "rejects.json").read_text())}
    assert listed == wanted and manifest["objects"] == len(wanted) and manifest["complete"]
    assert {p.name for p in out.glob("views-*.arrow")} == {f"views-{o}.arrow" for o in rendered & wanted}
    # the work folder keeps the finished shards of the objects the split does not use, and renders
    # the split's missing object to the same bytes as before
    assert {p.name for p in work.glob("views-*.arrow")} == {f"views-{o}.arrow" for o in rendered - {drop_unwanted}}
    for object_id in rendered - {drop_unwanted}:
        name = f"views-{object_id}.arrow"
        assert sha256_file(work / name) == sha256_file(tiny["reference"] / name)


def test_a_split_naming_objects_outside_the_index_is_a_clear_error(tiny, tmp_path):
    from pipeline.meshsets.splits import split_digest
    _split_of(tiny["index"], tmp_path / "split.json")
    document = json.loads((tmp_path / "split.json").read_text())
    document["splits"]["test"]["objects"]["not_in_the_index"] = "cat_a"
    document["digest"] = split_digest(document["splits"])
    (tmp_path / "split.json").write_text(json.dumps(document))
    result = subprocess.run(stage_command(tiny["params"], tiny["index"], tmp_path / "views",
                                          "--split", str(tmp_path / "split.json")),
                            env=stage_env(), capture_output=True, text=True, timeout=300)
    assert result.returncode == 2
    assert "split.json" in result.stderr and "not_in_the_index" in result.stderr and "rerun the split" in result.stderr
    assert not (tmp_path / "views").exists()
