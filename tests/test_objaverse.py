"""`python -m pipeline.meshsets.objaverse`: an LVIS annotation file and a folder of .glb files -> the
CSV manifest that meshes.source accepts."""
from __future__ import annotations

import csv
import json
import logging

from pathlib import Path

import pytest
import trimesh

from pipeline.meshsets import objaverse
from pipeline.meshsets.sources import build_index, discover_manifest
from pipeline.meshsets.objaverse import LvisError, load_lvis, select_lvis
from pipeline.params import MeshesConfig

ANNOTATIONS = {
    "mug": [f"mug{i}" for i in range(5)],
    "chair": [f"chair{i}" for i in range(4)],
    "kettle": ["kettle0", "kettle1"],
    "shoe": ["shoe0"],
}
ON_DISK = {"mug0", "mug1", "mug2", "mug3", "chair0", "chair1", "chair2", "kettle0", "stray"}


@pytest.fixture
def objaverse_dir(tmp_path):
    """LVIS file and Objaverse's nested layout glbs/000-NNN/<uid>.glb; some uids absent, one not annotated."""
    lvis = tmp_path / "lvis-annotations.json"
    lvis.write_text(json.dumps(ANNOTATIONS))
    box = trimesh.creation.box(extents=(1.0, 0.5, 0.3)).export(file_type="glb")
    for i, uid in enumerate(sorted(ON_DISK)):
        path = tmp_path / "glbs" / f"000-{i % 2:03d}" / f"{uid}.glb"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(box)
    return tmp_path, lvis


def read_csv(path):
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def test_manifest_has_the_chosen_categories_and_counts(objaverse_dir, caplog):
    base, lvis = objaverse_dir
    out = base / "data" / "objaverse.csv"
    argv = ["--lvis", str(lvis), "--glbs", str(base / "glbs"), "--out", str(out), "--categories", "mug", "chair",
            "kettle", "shoe", "--objects-per-category", "2", "--seed", "3", "--params", str(base / "none.yaml")]
    with caplog.at_level(logging.INFO):
        assert objaverse.main(argv) == 0
    rows = read_csv(out)
    assert list(rows[0]) == ["object_id", "category", "path"]
    by_category = {}
    for row in rows:
        by_category.setdefault(row["category"], []).append(row["object_id"])
        assert Path(row["path"]).is_absolute() and Path(row["path"]).is_file()  # outside the CSV's folder
    assert {c: len(v) for c, v in by_category.items()} == {"chair": 2, "kettle": 1, "mug": 2}
    assert all(uid in ON_DISK for v in by_category.values() for uid in v)
    # not on disk: mug4, chair3, kettle1, shoe0; the stray .glb is in no category
    assert "4 annotated uids of the chosen categories are not on disk" in caplog.text
    assert "1 local uids are not in the LVIS annotations" in caplog.text
    assert "1 chosen categories have no object on disk: shoe" in caplog.text
    # the meshes stage reads it as it is
    objects = discover_manifest(out)
    assert sorted(o.object_id for o in objects) == sorted(r["object_id"] for r in rows)
    index = build_index(MeshesConfig(source=str(out)), base / "meshes").to_pylist()
    assert all(r["status"] == "ok" for r in index) and len(index) == 5


def test_paths_below_the_csv_folder_are_relative(objaverse_dir):
    base, lvis = objaverse_dir
    out = base / "objaverse.csv"
    objaverse.build_manifest(lvis, base / "glbs", out, ["mug"], 3, seed=0)
    rows = read_csv(out)
    assert len(rows) == 3 and all(r["path"].startswith("glbs/000-") for r in rows)
    assert all((base / r["path"]).is_file() for r in rows)


def test_selection_is_seeded_and_independent_per_category():
    first = select_lvis(ANNOTATIONS, ON_DISK, ["mug", "chair"], 2, seed=0).objects
    assert first == select_lvis(ANNOTATIONS, ON_DISK, ["mug", "chair"], 2, seed=0).objects
    assert first == sorted(first, key=lambda o: (o[1], o[0]))
    draws = {tuple(select_lvis(ANNOTATIONS, ON_DISK, ["mug"], 2, seed=s).objects) for s in range(8)}
    assert len(draws) > 1
    # adding a category does not change another category's objects
    mugs = [o for o in first if o[1] == "mug"]
    assert [o for o in select_lvis(ANNOTATIONS, ON_DISK, ["mug"], 2, seed=0).objects] == mugs
    everything = select_lvis(ANNOTATIONS, ON_DISK, [], 100, seed=0)
    assert {c for _, c in everything.objects} == {"mug", "chair", "kettle"}  # all with something on disk
    assert len(everything.objects) == 8


def test_bad_requests_are_errors(objaverse_dir, tmp_path):
    base, lvis = objaverse_dir
    with pytest.raises(LvisError, match="teapot are not in the LVIS annotations"):
        select_lvis(ANNOTATIONS, ON_DISK, ["teapot"], 2, seed=0)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"mug": "mug0"}))
    with pytest.raises(LvisError, match="'mug' must map to a list of uid strings"):
        load_lvis(bad)
    bad.write_text("{not json")
    with pytest.raises(LvisError, match="bad.json: not a readable JSON file"):
        load_lvis(bad)
    out = tmp_path / "x.csv"
    assert objaverse.main(["--lvis", str(lvis), "--glbs", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert not out.exists()
