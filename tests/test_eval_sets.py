"""Extra mesh sets (evaluate.mesh_sets): indexed, rendered and packed as test pairs, scored beside test and val;
the development set's fetcher lays the pinned wheel's meshes out and refuses other bytes."""
from __future__ import annotations

import json
import zipfile
from dataclasses import replace

import pytest
import torch

from pipeline.stages import eval_sets
from pipeline.stages import evaluate
from pipeline.meshsets import pybullet as pybullet_set
from pipeline.params import parse_params
from sacpose.checkpoint import save_model
from sacpose.model import SACPose
from tests.synthetic_views import build_packed
from tests.tiny import TINY_LOSS, TINY_MODEL, tiny_params_sections

SETS = [{"name": "plain_mugs", "source": "procedural", "categories": ["mug", "chair"], "objects_per_category": 2,
         "appearance": {"parts": 0.0, "plain": 1.0}}]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval_sets")
    params = parse_params({"render": {"image_size": 48, "views_per_object": 4, "workers": 1},
                           "pack": {"eval_pairs_per_object": 3},
                           "evaluate": {"mesh_sets": SETS, "baselines": ["identity", "canonical"],
                                        "val_baselines": ["identity", "canonical"]}})
    paths = eval_sets.EvalSetsPaths(out=base / "eval_sets", work=base / "work")
    manifests = eval_sets.run(params, paths)
    return {"base": base, "params": params, "paths": paths, "manifests": manifests}


def test_every_object_of_the_set_is_a_test_object(built):
    manifest = built["manifests"]["plain_mugs"]
    assert manifest["categories"] == ["chair", "mug"]
    assert sorted(manifest["objects"]) == ["chair_0000", "chair_0001", "mug_0000", "mug_0001"]
    assert manifest["counts"]["pairs"] == 4 * 3
    assert (built["paths"].out / "plain_mugs" / "test" / "manifest.json").is_file()
    assert (built["paths"].out / "plain_mugs" / "index.parquet").is_file()


def test_a_rerun_renders_nothing_and_packs_the_same_bytes(built):
    shard = sorted((built["paths"].out / "plain_mugs" / "test").glob("*.arrow"))[0]
    before = shard.read_bytes()
    eval_sets.run(built["params"], built["paths"])
    assert shard.read_bytes() == before


def test_evaluate_scores_each_set_as_its_own_section(built, tmp_path):
    packed = build_packed(tmp_path / "packed")
    torch.manual_seed(0)
    save_model(tmp_path / "model.pt", SACPose(TINY_MODEL, TINY_LOSS).eval(), tiny_params_sections())
    paths = evaluate.EvaluatePaths(packed["shards"], tmp_path / "model.pt", tmp_path / "eval.json",
                                   tmp_path / "headline.json", tmp_path / "breakdown.json", tmp_path / "predictions.parquet", tmp_path / "plots",
                                   built["paths"].out)
    evaluate.run(built["params"], paths)
    report = json.loads(paths.metrics.read_text())
    assert list(report) == ["test", "val", "plain_mugs"]
    assert list(report["plain_mugs"]) == ["sacpose", "identity", "canonical"]
    assert report["plain_mugs"]["sacpose"]["pairs"] == 12
    symmetric = json.loads(paths.breakdown.read_text())["plain_mugs"]["up_to_symmetry"]
    assert symmetric["objects"] == 4 and set(symmetric["sacpose"]["per_category"]) == {"chair", "mug"}
    for method in ("sacpose", "identity", "canonical"):  # the least error over the symmetries: never above
        assert report["plain_mugs"][method]["mae_sym_deg"] <= report["plain_mugs"][method]["mae_deg"] + 1e-9
    import pyarrow.parquet as pq
    rows = pq.read_table(paths.predictions).to_pylist()
    assert sum(r["split"] == "plain_mugs" and r["method"] == "sacpose" for r in rows) == 12


def test_a_set_may_name_its_own_views_and_pairs_per_object(built, tmp_path):
    # one category: a set that is only scored needs no seen/unseen split
    dense = {**SETS[0], "name": "dense_mugs", "categories": ["mug"], "views_per_object": 8, "pairs_per_object": 10}
    sets = parse_params({"evaluate": {"mesh_sets": [SETS[0], dense]}}).evaluate.mesh_sets
    params = replace(built["params"], evaluate=replace(built["params"].evaluate, mesh_sets=sets))
    paths = eval_sets.EvalSetsPaths(out=tmp_path / "eval_sets", work=built["paths"].work)
    manifests = eval_sets.run(params, paths)
    rendered = json.loads((paths.work / "dense_mugs" / "views" / "manifest.json").read_text())
    assert rendered["rows"] == 2 * 8 and rendered["views_per_object"] == 8  # the main set renders 4 an object
    assert manifests["dense_mugs"]["counts"]["pairs"] == 2 * 10
    assert manifests["dense_mugs"]["pack"]["eval_pairs_per_object"] == 10
    assert manifests["plain_mugs"]["counts"] == built["manifests"]["plain_mugs"]["counts"]  # the others as before
    with pytest.raises(Exception, match="views_per_object"):
        parse_params({"evaluate": {"mesh_sets": [{**dense, "views_per_object": 1}]}})


def test_a_missing_set_is_a_clear_error(built, tmp_path):
    params = parse_params({"evaluate": {"mesh_sets": [{"name": "mine", "source": str(tmp_path / "nowhere")}]}})
    with pytest.raises(SystemExit, match="mine.*does not exist"):
        eval_sets.run(params, eval_sets.EvalSetsPaths(out=tmp_path / "out", work=tmp_path / "work"))


def test_set_names_are_checked():
    with pytest.raises(Exception, match="name"):
        parse_params({"evaluate": {"mesh_sets": [{"name": "test", "source": "procedural"}]}})
    with pytest.raises(Exception, match="duplicate"):
        parse_params({"evaluate": {"mesh_sets": [{"name": "a", "source": "procedural"},
                                                 {"name": "a", "source": "procedural"}]}})


def fake_wheel(path, bunny=b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"):
    with zipfile.ZipFile(path, "w") as archive:
        for g in range(5):
            for k in range(12):
                n = f"{g * 100 + k * 7:03d}"
                archive.writestr(f"pybullet_data/random_urdfs/{n}/{n}.obj", f"# rock {n}\nv 0 0 0\n")
        for name in ("duck.obj", "duck.mtl", "duckCM.png", "lego/lego.obj", "tray/tray_textured.obj"):
            archive.writestr(f"pybullet_data/{name}", f"# {name}\n")
        archive.writestr("pybullet_data/bunny.obj", bunny)
        archive.writestr("pybullet_data/plane.urdf", "<robot/>")  # not part of the set
    return path


def test_development_set_layout_and_pinned_digest(tmp_path):
    wheel = fake_wheel(tmp_path / "pybullet-3.2.7-fake.whl")
    root = pybullet_set.build_set(wheel, tmp_path / "set", expected_digest=None)
    categories = sorted(p.name for p in root.iterdir())
    assert categories == ["bunny", "duck", "lego", "rock_a", "rock_b", "rock_c", "rock_d", "rock_e", "tray"]
    assert len(list(root.rglob("*.obj"))) == 60 + 4
    assert (root / "rock_c" / "r214" / "214.obj").is_file() and not list(root.rglob("*.urdf"))
    digest = pybullet_set.set_digest(root)
    assert pybullet_set.build_set(wheel, root, expected_digest=digest) == root  # kept as it is
    other = fake_wheel(tmp_path / "pybullet-3.2.7-other.whl", bunny=b"v 0 0 0\n")
    with pytest.raises(pybullet_set.ExternalSetError, match="not the pinned"):
        pybullet_set.build_set(other, tmp_path / "set2", expected_digest=digest)
    assert not (tmp_path / "set2").exists() and not list(tmp_path.glob(".set2*"))  # nothing half written


def test_a_broken_wheel_is_a_clear_error(tmp_path):
    wheel = tmp_path / "pybullet-3.2.7-broken.whl"
    wheel.write_bytes(b"not a zip")
    with pytest.raises(pybullet_set.ExternalSetError, match="not a readable wheel"):
        pybullet_set.build_set(wheel, tmp_path / "set")
