"""Real-image protocols: LINEMOD's pair selection on hand-made poses, and the linemod / co3d sections of
metrics/eval.json end to end on the project's own BOP and CO3D fixtures."""
from __future__ import annotations

import dataclasses
from dataclasses import replace
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from pipeline.stages import evaluate
from pipeline.formats.real_export import export_bop
from pipeline.formats.real_export import export_co3d
from pipeline.config import to_mapping
from pipeline.params import parse_params
from pipeline.formats.real_views import RealView
from pipeline.evaluation.real import inplane_angle_deg, linemod_pairs, linemod_pairs_by_object, mean_over_groups, random_pairs, real_sections, zero_inplane
from sacpose.checkpoint import save_model
from sacpose.model import SACPose
from sacpose.predict import predict, read_rgba
from tests.real_fixtures import TRIM_TOP, rendered, rotation  # noqa: F401 - rendered is a fixture
from tests.tiny import TINY_LOSS, TINY_MODEL


def Rz(deg):
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t), 0], [np.sin(t), np.cos(t), 0], [0, 0, 1.0]])


def Rx(deg):
    t = np.deg2rad(deg)
    return np.array([[1.0, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])


def angle(R):
    return np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


# --- pair selection -----------------------------------------------------------------------------

def test_inplane_angle_is_the_first_zxz_euler_angle_and_zeroing_removes_it():
    rng = np.random.default_rng(0)
    for a, b, c in zip(rng.uniform(-179, 179, 20), rng.uniform(5, 175, 20), rng.uniform(-179, 179, 20)):
        R = Rz(a) @ Rx(b) @ Rz(c)
        assert inplane_angle_deg(R) == pytest.approx(a, abs=1e-9)
        assert np.allclose(zero_inplane(R), Rx(b) @ Rz(c))
        # the in-plane angle is a turn about the camera's own optical axis: the viewing direction stays
        assert np.allclose(zero_inplane(R)[2], R[2])


def test_pairs_are_judged_after_zeroing_the_inplane_angle():
    # views 0 and 1 look from the same direction, but one is rolled by 170 deg; view 2 is 100 deg from both
    R = np.stack([Rz(0) @ Rx(30), Rz(170) @ Rx(30), Rz(-20) @ Rx(130), Rz(45) @ Rx(80)])
    assert angle(R[1] @ R[0].T) == pytest.approx(170)  # raw: would fail the 90 deg limit
    pairs = linemod_pairs(R, 100, 90.0, np.random.default_rng(0))
    assert {tuple(p) for p in pairs} == {(0, 1), (1, 0), (0, 3), (3, 0), (1, 3), (3, 1), (2, 3), (3, 2)}


def test_the_limit_is_strict_and_configurable():
    R = np.stack([Rx(10), Rx(99), Rx(101)])  # zeroed angles: 89, 91, 2
    assert {tuple(p) for p in linemod_pairs(R, 100, 90.0, np.random.default_rng(0))} == {(0, 1), (1, 0), (1, 2), (2, 1)}
    assert len(linemod_pairs(R, 100, 89.0, np.random.default_rng(0))) == 2  # 89 is not below 89
    assert len(linemod_pairs(R, 100, 180.0, np.random.default_rng(0))) == 6


def random_rotations(n, seed):
    q = np.random.default_rng(seed).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1).reshape(n, 3, 3)


def test_the_draw_is_seeded_distinct_and_within_the_limit():
    R = random_rotations(40, 1)
    a = linemod_pairs(R, 50, 90.0, np.random.default_rng(7))
    assert np.array_equal(a, linemod_pairs(R, 50, 90.0, np.random.default_rng(7)))
    assert not np.array_equal(a, linemod_pairs(R, 50, 90.0, np.random.default_rng(8)))
    assert len(a) == 50 and len({tuple(p) for p in a}) == 50 and np.all(a[:, 0] != a[:, 1])
    zeroed = zero_inplane(R)
    assert all(angle(zeroed[r] @ zeroed[q].T) < 90 for q, r in a)
    every = linemod_pairs(R, 10_000, 90.0, np.random.default_rng(7))  # fewer candidates than asked: all of them
    assert len(every) < 40 * 39 and {tuple(p) for p in a} <= {tuple(p) for p in every}


def test_random_frame_pairs_are_distinct_and_seeded():
    pairs = random_pairs(6, 10, np.random.default_rng(3))
    assert len({tuple(p) for p in pairs}) == 10 and np.all(pairs[:, 0] != pairs[:, 1]) and pairs.max() < 6
    assert np.array_equal(pairs, random_pairs(6, 10, np.random.default_rng(3)))
    assert len(random_pairs(3, 10, np.random.default_rng(3))) == 6


def test_one_objects_pairs_do_not_depend_on_the_others():
    cfg = parse_params({}).evaluate.linemod
    R = random_rotations(30, 2)
    views = [RealView("cat" if i < 15 else "duck", "x", Path("a"), Path("b"), np.eye(3), R[i], np.zeros(3))
             for i in range(30)]
    both = linemod_pairs_by_object(views, dataclasses.replace(cfg, pairs_per_object=20))
    alone = linemod_pairs_by_object(views[:15], dataclasses.replace(cfg, pairs_per_object=20))
    assert np.array_equal(both["cat"], alone["cat"]) and both["duck"].min() >= 15
    reseeded = linemod_pairs_by_object(views[:15], dataclasses.replace(cfg, pairs_per_object=20, seed=1))
    assert not np.array_equal(reseeded["cat"], alone["cat"])


def test_mean_over_objects_averages_each_metric():
    groups = {"a": {"pairs": 2, "mae_deg": 10.0, "median_deg": 10.0, "acc15": 1.0, "acc30": 1.0},
              "b": {"pairs": 6, "mae_deg": 50.0, "median_deg": 40.0, "acc15": 0.0, "acc30": 0.5}}
    assert mean_over_groups(groups, (15, 30)) == {"pairs": 8, "mae_deg": 30.0, "median_deg": 25.0, "acc15": 0.5,
                                                  "acc30": 0.75}


# --- end to end ---------------------------------------------------------------------------------

TINY = replace(TINY_MODEL, canonical_inplane=True)  # the real-image path turns photos canonically


@pytest.fixture(scope="module")
def scored(rendered, tmp_path_factory):
    """evaluate.run with both roots set, in a folder without packed splits: only the real sections."""
    base = tmp_path_factory.mktemp("real_eval")
    export_bop(rendered["views"], base / "lm")
    export_co3d(rendered["views"], base / "co3d", trim_top=TRIM_TOP)
    torch.manual_seed(0)
    model = SACPose(TINY, TINY_LOSS).eval()
    params = parse_params({
        "model": to_mapping(TINY), "train": {"batch_size": 8, "device": "cpu"},
        "evaluate": {"linemod": {"root": str(base / "lm"), "objects": ["1", "2", "3"], "pairs_per_object": 6},
                     "co3d": {"root": str(base / "co3d"), "categories": ["car", "mug"], "pairs_per_sequence": 5},
                     "mesh_sets": []}})
    save_model(base / "sacpose.pt", model, {"model": to_mapping(TINY), "loss": to_mapping(TINY_LOSS)})
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(base)
        report = evaluate.run(params, evaluate.EvaluatePaths(
            shards=base / "data" / "shards", model=base / "sacpose.pt", metrics=base / "metrics" / "eval.json",
            headline=base / "metrics" / "headline.json", breakdown=base / "metrics" / "eval_breakdown.json", predictions=base / "metrics" / "predictions.parquet",
            plots=base / "metrics" / "plots", eval_sets=base / "data" / "eval_sets"))
    return {**rendered, "base": base, "report": report, "model": model, "params": params,
            "eval": json.loads((base / "metrics" / "eval.json").read_text()),
            "breakdown": json.loads((base / "metrics" / "eval_breakdown.json").read_text()),
            "rows": pq.read_table(base / "metrics" / "predictions.parquet").to_pylist()}


def test_linemod_section_has_per_object_rows_and_their_mean(scored):
    section, breakdown = scored["eval"]["linemod"], scored["breakdown"]["linemod"]
    assert list(section) == ["sacpose", "identity", "canonical", "sift"]  # eval.json: the headline numbers only
    assert all(set(s) == {"pairs", "mae_deg", "median_deg", "acc15", "acc30"} for s in section.values())
    assert breakdown["protocol"]["pairs"] == 18 and breakdown["protocol"]["average"].startswith("per object")
    for method in ("sacpose", "identity", "canonical", "sift"):
        objects = breakdown[method]["per_object"]
        assert sorted(objects) == ["obj_000001", "obj_000002", "obj_000003"]
        assert all(o["pairs"] == 6 for o in objects.values())
        for key in ("mae_deg", "median_deg", "acc15", "acc30"):
            assert section[method][key] == pytest.approx(np.mean([o[key] for o in objects.values()]))


def test_identity_scores_the_rendered_relative_angles_of_pairs_under_90_deg(scored):
    by_object = {}
    for (object_id, view), record in scored["records"].items():
        by_object.setdefault(object_id, {})[view] = rotation(record)
    all_angles = {o: sorted(angle(R[r] @ R[q].T) for q in R for r in R if q != r) for o, R in by_object.items()}
    names = {f"obj_{i:06d}": o for i, o in enumerate(sorted(by_object), start=1)}
    rows = [r for r in scored["rows"] if r["split"] == "linemod" and r["method"] == "identity"]
    assert len(rows) == 18
    for row in rows:
        assert row["error_deg"] == pytest.approx(row["gt_angle_deg"], abs=1e-6)
        candidates = np.array(all_angles[names[row["object_id"]]])
        assert np.min(np.abs(candidates - row["gt_angle_deg"])) < 1e-4  # a real pair of that object's views
        assert row["gt_angle_deg"] < 90 + 1e-6  # the renders have no roll: zeroed and raw angles agree


def test_model_rows_are_what_predict_says_on_the_same_photos(scored):
    """The section's model path is sacpose.predict's: the same crop, canonical turn and unfolding."""
    from pipeline.formats.bop import read_bop
    instances = {(i.obj_id, i.image_id): i for i in read_bop(scored["base"] / "lm").instances}
    rows = {(r["object_id"], r["pair_id"]): r for r in scored["rows"] if r["split"] == "linemod" and r["method"] == "sacpose"}
    gt = {(r["object_id"], r["pair_id"]): r for r in scored["rows"] if r["split"] == "linemod" and r["method"] == "identity"}
    checked = 0
    for key, row in list(rows.items())[:4]:
        dR_gt = np.asarray(gt[key]["dR_gt"]).reshape(3, 3)
        obj_id = int(key[0].removeprefix("obj_"))
        views = [i for (o, _), i in instances.items() if o == obj_id]
        for q in views:  # find the pair's two images from its ground truth
            for r in views:
                if q is not r and np.allclose(r.R @ q.R.T, dR_gt, atol=1e-9):
                    dR = predict(scored["model"], read_rgba(q.rgb_path, q.mask_path), read_rgba(r.rgb_path, r.mask_path)).dR
                    assert np.allclose(dR, np.asarray(row["dR_pred"]).reshape(3, 3), atol=2e-3)
                    checked += 1
    assert checked >= 4


def test_co3d_section_scores_all_pairs_per_category(scored):
    section, breakdown = scored["eval"]["co3d"], scored["breakdown"]["co3d"]
    assert breakdown["protocol"]["pairs"] == 10 and breakdown["protocol"]["skipped"] == {}
    for method in ("sacpose", "identity", "canonical", "sift"):
        assert sorted(breakdown[method]["per_category"]) == ["car", "mug"]
        assert section[method]["pairs"] == 10
    rows = [r for r in scored["rows"] if r["split"] == "co3d" and r["method"] == "identity"]
    assert section["identity"]["mae_deg"] == pytest.approx(np.mean([r["gt_angle_deg"] for r in rows]))
    assert {r["object_id"] for r in rows} == {"car/car_0000", "mug/mug_0000"}


def test_sections_are_off_by_default(repo_root):
    from pipeline.params import load_params
    for params in (parse_params({}), load_params(repo_root / "params.yaml")):
        assert params.evaluate.linemod.root is None and params.evaluate.co3d.root is None
        assert real_sections({}, params, torch.device("cpu")) == {}  # nothing read, no section added


def test_black_background_zeroes_the_photo_outside_the_mask(rendered, tmp_path):
    """background: black is predict's convention; keep leaves the photo's pixels (here: a grey wall)."""
    from pipeline.evaluation.real import encode_photo
    from pipeline.pairs.shards import decode_view
    record = next(iter(rendered["records"].values()))
    rgb = cv2.imdecode(np.frombuffer(record["rgb_png"], np.uint8), cv2.IMREAD_COLOR)
    mask = cv2.imdecode(np.frombuffer(record["mask_png"], np.uint8), cv2.IMREAD_GRAYSCALE) > 127
    rgb[~mask] = 90
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    cv2.imwrite(str(tmp_path / "mask.png"), mask.astype(np.uint8) * 255)
    view = RealView("u", "g", tmp_path / "rgb.png", tmp_path / "mask.png", np.eye(3), np.eye(3), np.zeros(3))
    kept, black = (decode_view(encode_photo(view, b)["rgba"]) for b in ("keep", "black"))
    outside = kept[..., 3] == 0
    assert outside.any() and np.all(kept[outside][:, :3] == 90) and np.all(black[outside][:, :3] == 0)
    assert np.array_equal(kept[~outside], black[~outside])


def busy_photo(tmp_path, h=200, w=260, centre=(150, 90), axes=(30, 6)):
    """A random-noise photo (a busy wall) with a long thin object mask, and its RealView."""
    rgb = np.random.default_rng(0).integers(0, 256, (h, w, 3), dtype=np.uint8)
    mask = np.zeros((h, w), np.uint8)
    cv2.ellipse(mask, centre, axes, 20.0, 0, 360, 255, -1)  # long and thin: the crop is mostly padding
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb[..., ::-1])
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    K = np.array([[100.0, 0, w / 2 + 1], [0, 100.0, h / 2 - 3], [0, 0, 1]])
    return rgb, mask, RealView("u", "g", tmp_path / "rgb.png", tmp_path / "mask.png", K, np.eye(3), np.zeros(3))


@pytest.mark.parametrize("turn, any_turn", [(0.0, False), (None, False), (0.0, True), (37.0, True), (90.0, True),
                                            (145.0, True), (-120.0, True), (None, True)])
def test_the_stored_crop_holds_every_pixel_the_model_crop_reads(tmp_path, turn, any_turn):
    """With background: keep, the model input from the packed crop equals the one from the whole photo:
    unturned and at the canonical turn (None) for evaluation, at any turn for training."""
    from pipeline.evaluation.real import encode_photo
    from pipeline.pairs.shards import decode_view
    from sacpose.preprocess import canonical_turn_deg, prepare_view
    rgb, mask, view = busy_photo(tmp_path)
    h, w = mask.shape
    stored = encode_photo(view, "keep", any_turn=any_turn)
    crop = decode_view(stored["rgba"])
    assert crop.shape[0] * crop.shape[1] < h * w / 2  # a crop, not the photo
    full = np.zeros((w, w, 4), np.uint8)  # the photo on its square canvas
    full[:h, :, :3], full[:h, :, 3] = rgb, mask
    turn = canonical_turn_deg(full) if turn is None else turn
    principal = tuple(view.K[:2, 2])
    expected, _, _ = prepare_view(full, 32, None, turn, principal_point=principal, uint8=True)
    outline = np.asarray(stored["outline"], dtype=np.float64).reshape(-1, 2)
    got, _, _ = prepare_view(crop, 32, stored["image_size"], turn, None, (stored["x0"], stored["y0"]), principal,
                             outline, uint8=True)
    assert np.array_equal(got.numpy(), expected.numpy())


def test_a_large_object_is_stored_downscaled_with_its_intrinsics(tmp_path):
    from pipeline.evaluation.real import MAX_BOX_PX, encode_photo
    _, mask, view = busy_photo(tmp_path, h=900, w=1200, centre=(600, 450), axes=(400, 120))
    rows, cols = np.nonzero(mask)
    side = max(np.ptp(rows), np.ptp(cols)) + 1
    stored = encode_photo(view, "black")
    K = np.asarray(stored["K"]).reshape(3, 3)
    scale = K[0, 0] / view.K[0, 0]
    assert scale == pytest.approx(MAX_BOX_PX / side, rel=2e-3)
    assert stored["image_size"] == round(1200 * scale)
    assert K[0, 2] == pytest.approx(view.K[0, 2] * scale, rel=1e-6)  # the principal point moves with the pixels
    assert stored["mask_area"] == pytest.approx(mask.astype(bool).sum() * scale ** 2, rel=0.02)


def test_the_report_page_shows_both_sections(scored, tmp_path, monkeypatch):
    from pipeline.stages import report
    page = report.write_page(scored["eval"], scored["breakdown"], {}, tmp_path).read_text()
    section = scored["eval"]["linemod"]
    assert '<table id="linemod">' in page and '<table id="co3d">' in page
    assert "obj_000002<br>" in page and "SAC-Pose (paper)</td>" in page and "27.2 / 76.2 / 41.8" in page
    sift = section["sift"]
    assert f"{sift['mae_deg']:.1f} / {100 * sift['acc30']:.1f} / {100 * sift['acc15']:.1f}" in page
    assert f"<td>linemod</td><td>identity</td><td>{section['identity']['pairs']}</td>" in page  # the main table too
