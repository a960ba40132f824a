"""pack: pair selection (angle and mask bounds, counts), stored ground truth, fixed eval perturbations."""
import json

import numpy as np
import pyarrow as pa
import pytest
import torch

from pipeline.pairs import augment
from pipeline.pairs.packing import check_packed
from pipeline.pairs.selection import candidate_pairs, relative_rotation, select_pairs
from pipeline.params import PackConfig
from pipeline.meshsets.splits import LeakageError
from render.camera import rot_z as rot_z_rad
from sacpose.geometry import angular_error_deg
from tests.synthetic_views import OBJECTS, TEST_CATEGORIES, build_packed, input_views


def rot_z(deg):
    return rot_z_rad(np.deg2rad(deg))


def rot_x(deg):
    t = np.deg2rad(deg)
    return np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    return build_packed(tmp_path_factory.mktemp("packed"), empty={"alpha_0001": (0, 3)})


def pairs_of(split_dir):
    manifest = json.loads((split_dir / "manifest.json").read_text())
    tables = []
    for shard in manifest["shards"]:
        views = pa.ipc.open_file(pa.memory_map(str(split_dir / shard["views"]["file"]))).read_all().to_pylist()
        for p in pa.ipc.open_file(pa.memory_map(str(split_dir / shard["pairs"]["file"]))).read_all().to_pylist():
            tables.append((p, views[p["query"]], views[p["ref"]]))
    return manifest, tables


def test_candidates_respect_the_angle_bound_strictly_and_skip_self_pairs():
    angles = np.array([0.0, 30.0, 60.0, 89.0, 90.0, 120.0])
    R = np.stack([rot_x(a) @ rot_z(17.0) for a in angles])
    pairs, found = candidate_pairs(R, np.full(6, 100), max_angle_deg=90.0, min_mask_px=25)
    expected = {(i, j) for i in range(6) for j in range(6) if i != j and abs(angles[i] - angles[j]) < 90}
    assert {tuple(p) for p in pairs} == expected
    assert (0, 4) not in expected and (1, 4) in expected  # exactly 90 deg is out, 60 is in
    assert np.allclose(found, [abs(angles[i] - angles[j]) for i, j in pairs])
    assert [tuple(p) for p in pairs] == sorted(tuple(p) for p in pairs)


def test_candidates_need_both_masks_at_least_min_mask_px():
    R = np.stack([rot_x(a) for a in (0, 10, 20)])
    pairs, _ = candidate_pairs(R, np.array([25, 24, 100]), max_angle_deg=90.0, min_mask_px=25)
    assert {tuple(p) for p in pairs} == {(0, 2), (2, 0)}


def test_train_and_eval_counts_are_seeded_subsets():
    R = np.stack([rot_x(a) @ rot_z(40.0) for a in np.linspace(0, 80, 8)])  # all 56 under 90 deg
    areas = np.full(8, 500)
    all_pairs, _ = candidate_pairs(R, areas, 90.0, 25)
    config = PackConfig(train_pairs_per_object=10, eval_pairs_per_object=20, seed=1)
    train, _ = select_pairs("x_0001", R, areas, config, train=True)
    assert len(train) == 10 and {tuple(p) for p in train} <= {tuple(p) for p in all_pairs}
    assert np.array_equal(train, select_pairs("x_0001", R, areas, config, train=True)[0])
    assert not np.array_equal(train, select_pairs("x_0002", R, areas, config, train=True)[0])
    evaluation, _ = select_pairs("x_0001", R, areas, config, train=False)
    assert len(evaluation) == 20 and len(all_pairs) == 56
    everything, _ = select_pairs("x_0001", R, areas, PackConfig(eval_pairs_per_object=100), train=False)
    assert np.array_equal(everything, all_pairs)  # all ordered pairs when under the cap


def test_packed_pairs_obey_bounds_and_store_the_view_rotations(packed):
    source = input_views(packed["views"])
    config = PackConfig(train_pairs_per_object=10, eval_pairs_per_object=8)
    for name in ("train", "val", "test"):
        manifest, rows = pairs_of(packed["shards"] / name)
        assert manifest["counts"]["pairs"] == len(rows) > 0
        assert [p["pair_id"] for p, _, _ in rows] == list(range(len(rows)))
        per_object = {}
        for p, q, r in rows:
            assert p["object_id"] == q["object_id"] == r["object_id"] and q["view"] != r["view"]
            assert (p["query_view"], p["ref_view"]) == (q["view"], r["view"])
            assert q["mask_area"] >= config.min_mask_px and r["mask_area"] >= config.min_mask_px
            R_q = np.reshape(source[(p["object_id"], q["view"])]["R"], (3, 3))
            R_r = np.reshape(source[(p["object_id"], r["view"])]["R"], (3, 3))
            dR = np.reshape(p["dR"], (3, 3))
            assert np.allclose(dR, R_r @ R_q.T, atol=1e-12)  # dR = R_ref R_query^T of the render
            assert np.allclose(dR.T @ R_r, R_q, atol=1e-12)  # R_query = dR^T R_ref round trip
            assert np.isclose(p["angle_deg"], float(angular_error_deg(torch.eye(3, dtype=torch.float64), torch.from_numpy(dR)))) and p["angle_deg"] < 90.0
            per_object[p["object_id"]] = per_object.get(p["object_id"], 0) + 1
        cap = config.train_pairs_per_object if name == "train" else config.eval_pairs_per_object
        assert max(per_object.values()) <= cap


def test_empty_views_are_never_paired(packed):
    _, rows = pairs_of(packed["shards"] / "train")
    used = {(q["object_id"], q["view"]) for _, q, _ in rows} | {(r["object_id"], r["view"]) for _, _, r in rows}
    assert ("alpha_0001", 0) not in used and ("alpha_0001", 3) not in used


def test_eval_perturbations_are_fixed_in_the_shard_and_train_has_none(packed):
    _, test_rows = pairs_of(packed["shards"] / "test")
    thetas = np.array([p["ref_theta_deg"] for p, _, _ in test_rows])
    assert np.all(np.abs(thetas) <= 180) and np.std(thetas) > 30  # U[-180, 180]
    assert all(p["query_theta_deg"] == 0 for p, _, _ in test_rows)  # only the reference is turned
    kinds = {p["query_bg"] for p, _, _ in test_rows} | {p["ref_bg"] for p, _, _ in test_rows}
    assert kinds <= set(augment.SYNTHETIC_KINDS) and len(kinds) >= 2
    _, train_rows = pairs_of(packed["shards"] / "train")
    assert all(p["ref_theta_deg"] == p["query_theta_deg"] == 0 and p["query_bg"] == p["ref_bg"] == 0
               for p, _, _ in train_rows)


def test_packed_splits_do_not_leak(packed):
    manifests = {n: json.loads((packed["shards"] / n / "manifest.json").read_text()) for n in ("train", "val", "test")}
    assert manifests["test"]["categories"] == list(TEST_CATEGORIES)
    assert not set(manifests["train"]["categories"]) & set(TEST_CATEGORIES)
    assert set(manifests["test"]["objects"]) == {o for o, c in OBJECTS.items() if c in TEST_CATEGORIES}
    _, rows = pairs_of(packed["shards"] / "train")
    assert not {p["category"] for p, _, _ in rows} & set(TEST_CATEGORIES)
    check_packed(manifests)
    manifests["train"]["categories"].append("gamma")
    with pytest.raises(LeakageError, match="test categories gamma are in train"):
        check_packed(manifests)


def test_relative_rotation_convention():
    R_q, R_r = rot_x(20) @ rot_z(50), rot_z(-30) @ rot_x(70)
    dR = relative_rotation(R_q, R_r)
    x_world = np.array([0.3, -0.2, 0.9])
    assert np.allclose(dR @ (R_q @ x_world), R_r @ x_world)  # query-camera -> reference-camera coordinates
