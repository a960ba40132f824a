"""split: unseen test categories, seen-category validation, leakage checks, the stage entry point."""
import json
import logging

import pyarrow as pa
import pytest
import yaml

from pipeline.stages import split as split_stage
from pipeline.meshsets.index import INDEX_SCHEMA, write_index
from pipeline.params import SplitConfig
from pipeline.meshsets.splits import LeakageError, SplitError, check_split, make_split, split_digest
from tests.synthetic_views import index_rows

ROWS = index_rows({"chair": 10, "mug": 10, "lamp": 6, "car": 8, "bench": 4}, rejected=("mug_0003",))


def test_explicit_test_categories_and_val_fraction():
    doc = make_split(ROWS, SplitConfig(test_categories=("mug", "lamp"), val_fraction=0.2, seed=3))
    splits = doc["splits"]
    assert splits["test"]["categories"] == ["lamp", "mug"]
    assert set(splits["test"]["objects"].values()) == {"lamp", "mug"}
    assert "mug_0003" not in splits["test"]["objects"]  # rejected meshes are never used
    assert len(splits["test"]["objects"]) == 6 + 9
    assert splits["train"]["categories"] == splits["val"]["categories"] == ["bench", "car", "chair"]
    val = splits["val"]["objects"]
    assert sum(c == "chair" for c in val.values()) == 2 and sum(c == "car" for c in val.values()) == 2
    assert sum(c == "bench" for c in val.values()) == 1  # round(0.8)
    for name in ("train", "val", "test"):
        ids = list(splits[name]["objects"])
        assert ids == sorted(ids)
    assert doc["params"]["test_categories"] == ["mug", "lamp"] and doc["digest"] == split_digest(splits)


def test_no_object_and_no_test_category_in_train():
    for seed in range(5):
        doc = make_split(ROWS, SplitConfig(test_category_count=2, seed=seed, val_fraction=0.3,
                                           train_objects_per_category=0))  # every object: none left out
        s = doc["splits"]
        train, val, test = (set(s[n]["objects"]) for n in ("train", "val", "test"))
        assert not (train & val or train & test or val & test)
        assert not set(s["test"]["categories"]) & set(s["train"]["categories"])
        assert not {c for c in s["train"]["objects"].values()} & set(s["test"]["categories"])
        assert train | val | test == {r["object_id"] for r in ROWS if r["status"] == "ok"}


def test_every_seen_category_keeps_a_training_object():
    rows = index_rows({"a": 1, "b": 2, "c": 3})
    doc = make_split(rows, SplitConfig(test_categories=("c",), val_fraction=0.9))
    assert doc["splits"]["train"]["categories"] == ["a", "b"]
    assert doc["counts"]["val"]["objects"] == 1  # b: one of two; a: its only object stays in train


def test_deterministic_and_seeded():
    config = SplitConfig(test_category_count=2, seed=7, val_fraction=0.25)
    assert json.dumps(make_split(ROWS, config)) == json.dumps(make_split(list(reversed(ROWS)), config))
    other = make_split(ROWS, SplitConfig(test_category_count=2, seed=8, val_fraction=0.25))
    assert other["digest"] != make_split(ROWS, config)["digest"]


def test_unknown_test_category_lists_the_available_ones():
    with pytest.raises(SplitError, match=r"teapot not in the mesh set; available categories: "
                                         r"bench, car, chair, lamp, mug"):
        make_split(ROWS, SplitConfig(test_categories=("chair", "teapot")))


def test_holding_out_everything_is_an_error():
    with pytest.raises(SplitError, match="leaves no training category"):
        make_split(ROWS, SplitConfig(test_category_count=5))
    with pytest.raises(SplitError, match="nothing to train on"):
        make_split(ROWS, SplitConfig(test_categories=("bench", "car", "chair", "lamp", "mug")))
    with pytest.raises(SplitError, match="at least 2"):
        make_split(index_rows({"a": 3}), SplitConfig(test_category_count=1))


def _tamper(doc, change):
    change(doc["splits"])
    doc["digest"] = split_digest(doc["splits"])  # a consistent but leaking document
    return doc


def test_leakage_is_an_error_not_a_warning():
    doc = make_split(ROWS, SplitConfig(test_categories=("mug",)))
    leaked_object = _tamper(json.loads(json.dumps(doc)),
                            lambda s: s["train"]["objects"].update({next(iter(s["test"]["objects"])): "mug"}))
    with pytest.raises(LeakageError, match="is in both"):
        check_split(leaked_object)

    def move_category(s):
        s["train"]["objects"]["mug_0099"] = "mug"
        s["train"]["categories"] = sorted(s["train"]["categories"] + ["mug"])
    with pytest.raises(LeakageError, match="test .unseen. categories mug also appear in train"):
        check_split(_tamper(json.loads(json.dumps(doc)), move_category))

    edited = json.loads(json.dumps(doc))
    edited["splits"]["val"]["objects"].clear()
    with pytest.raises(SplitError, match="digest does not match"):
        check_split(edited)


def _write_index(path, rows):
    full = [{**{f.name: None for f in INDEX_SCHEMA}, "source_path": "", "mesh_path": "", "sha256": "",
             "n_vertices": 0, "n_faces": 0, "extent_x": 1.0, "extent_y": 1.0, "extent_z": 1.0,
             "transform": [0.0] * 16, "reason": "", **r} for r in rows]
    write_index(pa.Table.from_pylist(full, schema=INDEX_SCHEMA), path)


def test_stage_writes_split_json_and_reports_bad_requests(tmp_path, caplog):
    index, out, params = tmp_path / "index.parquet", tmp_path / "split.json", tmp_path / "params.yaml"
    _write_index(index, ROWS)
    params.write_text(yaml.safe_dump({"split": {"test_categories": ["lamp"], "val_fraction": 0.1, "seed": 0}}))
    argv = ["--params", str(params), "--index", str(index), "--out", str(out)]
    assert split_stage.main(argv) == 0
    first = out.read_bytes()
    doc = json.loads(first)
    assert doc["splits"]["test"]["categories"] == ["lamp"]
    assert split_stage.main(argv) == 0 and out.read_bytes() == first  # byte-identical rerun

    params.write_text(yaml.safe_dump({"split": {"test_categories": ["sofa"]}}))
    with caplog.at_level(logging.ERROR):
        assert split_stage.main(argv) == 2
    assert "sofa not in the mesh set; available categories: bench, car, chair, lamp, mug" in caplog.text


def test_train_only_categories_are_never_unseen_and_do_not_change_the_draw():
    plain = make_split(ROWS, SplitConfig(test_category_count=2, seed=5))
    rows = ROWS + index_rows({"assembly": 12})
    with_family = make_split(rows, SplitConfig(test_category_count=2, seed=5, train_only_categories=("assembly",)))
    assert with_family["splits"]["test"]["categories"] == plain["splits"]["test"]["categories"]
    assert "assembly" in with_family["splits"]["train"]["categories"]
    for seed in range(20):  # whatever the seed, the family trains
        doc = make_split(rows, SplitConfig(test_category_count=3, seed=seed, train_only_categories=("assembly",)))
        assert "assembly" not in doc["splits"]["test"]["categories"]
    with pytest.raises(SplitError, match="train_only_categories"):
        make_split(rows, SplitConfig(test_categories=("assembly", "mug"), train_only_categories=("assembly",)))


def test_train_objects_per_category_caps_seen_training_objects_only():
    rows = ROWS + index_rows({"assembly": 12})
    full = make_split(rows, SplitConfig(test_categories=("lamp",), val_fraction=0.2, seed=2,
                                        train_only_categories=("assembly",), train_objects_per_category=0))
    capped = make_split(rows, SplitConfig(test_categories=("lamp",), val_fraction=0.2, seed=2,
                                          train_only_categories=("assembly",), train_objects_per_category=3))
    f, c = full["splits"], capped["splits"]
    assert c["test"] == f["test"] and c["val"] == f["val"]  # unseen categories and validation untouched
    train = c["train"]["objects"]
    per_category = {cat: sum(v == cat for v in train.values()) for cat in c["train"]["categories"]}
    assert per_category == {"assembly": 10, "bench": 3, "car": 3, "chair": 3, "mug": 3}  # the family is not capped
    assert set(train) <= set(f["train"]["objects"])  # a subset of the uncapped training objects
    assert capped["left_out_objects"] == len(f["train"]["objects"]) - len(train) > 0 and full["left_out_objects"] == 0
    again = make_split(rows, SplitConfig(test_categories=("lamp",), val_fraction=0.2, seed=2,
                                              train_only_categories=("assembly",), train_objects_per_category=3))
    assert again["digest"] == capped["digest"]  # deterministic
    check_split(capped)
    roomy = make_split(rows, SplitConfig(test_categories=("lamp",), val_fraction=0.2, seed=2,
                                         train_only_categories=("assembly",), train_objects_per_category=100))
    assert roomy["splits"] == f  # a cap above every category's count changes nothing


def test_split_stage_warns_when_the_cap_leaves_objects_out(tmp_path, caplog):
    index, params, out = tmp_path / "index.parquet", tmp_path / "params.yaml", tmp_path / "split.json"
    _write_index(index, ROWS)
    params.write_text(yaml.safe_dump({"split": {"test_categories": ["lamp"], "train_objects_per_category": 2}}))
    with caplog.at_level(logging.WARNING):
        assert split_stage.main(["--params", str(params), "--index", str(index), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["left_out_objects"] > 0
    assert f"left out: {doc['left_out_objects']} objects" in caplog.text and "0 trains on every object" in caplog.text
