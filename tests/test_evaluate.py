"""pipeline.stages.evaluate: a canonical-turn model's predictions come back in the frames of the packed images."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from pipeline.evaluation import scoring
from pipeline.stages import evaluate
from pipeline.pairs.loader import PairDataset, make_loader
from pipeline.params import parse_params
from sacpose.model import SACPose
from sacpose.preprocess import fold_inplane
from sacpose.training import rotation_errors
from tests.synthetic_views import build_packed
from tests.tiny import TINY_LOSS, TINY_MODEL

TINY = TINY_MODEL


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    return build_packed(tmp_path_factory.mktemp("packed"))


@pytest.mark.parametrize("canonical", [False, True])
def test_model_predictions_are_unfolded_to_the_packed_frames(packed, canonical):
    torch.manual_seed(0)
    model = SACPose(replace(TINY, canonical_inplane=canonical), TINY_LOSS).eval()
    params = parse_params({"train": {"batch_size": 5}})
    split_dir = packed["shards"] / "test"
    dataset = PairDataset(split_dir, 32, augment=False)
    result = scoring.run_model(model, split_dir, params, torch.device("cpu"))
    errors = scoring.score(scoring.ground_truth(dataset), result.dR)
    # the same model scored in the frames it saw (error angles do not depend on the frame)
    seen = rotation_errors(model, make_loader(split_dir, 32, 5, canonical=canonical), torch.device("cpu"))
    by_id = dict(zip(seen["pair_id"].tolist(), seen["error_deg"]))
    assert np.allclose(errors, [by_id[int(p)] for p in dataset.pairs["pair_id"]], atol=1e-3)


def test_canonical_baseline_is_identity_between_the_canonically_turned_images(packed):
    dataset = PairDataset(packed["shards"] / "test", 32, augment=False)
    result = scoring.run_canonical(dataset)
    canonical = PairDataset(packed["shards"] / "test", 32, augment=False, canonical=True)
    for i in range(len(dataset)):
        label = canonical[i]["dR"].double().numpy()  # dR between the turned images
        assert np.isclose(scoring.score(scoring.ground_truth(dataset)[i:i + 1], result.dR[i:i + 1])[0],
                          np.degrees(np.arccos(np.clip((np.trace(label) - 1) / 2, -1, 1))), atol=1e-3)


def test_further_models_are_scored_on_the_same_pairs(packed):
    """evaluate.compare_models: e.g. the `global` ablation beside the main model, same pairs, same table."""
    torch.manual_seed(0)
    models = {"sacpose": SACPose(TINY, TINY_LOSS).eval(),
              "global": SACPose(replace(TINY, regression="global", canonical_inplane=True), TINY_LOSS).eval()}
    params = parse_params({"model": {"image_size": 32}, "evaluate": {"baselines": ["identity", "canonical"]}})
    report, breakdown, curves, rows = scoring.evaluate_split(packed["shards"] / "test", models, params, torch.device("cpu"))
    assert list(report) == ["sacpose", "global", "identity", "canonical"] == list(curves)
    pairs = len(PairDataset(packed["shards"] / "test", 32))
    ids = {m: [r["pair_id"] for r in rows if r["method"] == m] for m in report}
    assert all(len(v) == pairs and v == ids["sacpose"] for v in ids.values())
    assert report["sacpose"]["mae_deg"] != report["global"]["mae_deg"]


def test_sift_uses_each_views_stored_intrinsics(packed, monkeypatch):
    """External data need not share render.hfov_deg: the crop's K comes from the view's own K."""
    dataset = PairDataset(packed["shards"] / "test", 32, augment=False)
    _, _, K_crop = scoring.sift_view(dataset, 0, 0.0)
    dataset.view_K = dataset.view_K.copy()
    dataset.view_K[0] = dataset.view_K[0] @ np.diag([2.0, 2.0, 1.0])  # twice the focal length
    _, _, K_long = scoring.sift_view(dataset, 0, 0.0)
    assert np.isclose(K_long[0, 0], 2 * K_crop[0, 0]) and np.isclose(K_long[1, 1], 2 * K_crop[1, 1])


def pair_numbered_answers(dataset, seed, indices):
    """A stand-in for scoring.sift_pairs whose answer names its pair: Rz(pair index + seed degrees)."""
    turns = [fold_inplane(np.eye(3), float(i) + seed) for i in indices]
    return np.stack(turns), sum(int(i) % 2 for i in indices)


def test_sift_over_processes_gives_the_serial_answers_in_pair_order(packed, monkeypatch):
    monkeypatch.setattr(scoring, "SIFT_CHUNK", 3)  # several chunks even on the small test split
    dataset = PairDataset(packed["shards"] / "test", 32, augment=False)
    expected = pair_numbered_answers(dataset, 5, range(len(dataset)))
    for workers in (1, 2):
        result = scoring.run_sift(dataset, seed=5, workers=workers, solve=pair_numbered_answers)
        assert np.array_equal(result.dR, expected[0]) and result.fallbacks == expected[1]
    # the real solver in spawned processes: the same answers as in this one
    serial, parallel = (scoring.run_sift(dataset, seed=0, workers=w) for w in (1, 2))
    assert len(serial.dR) == len(dataset) and np.array_equal(serial.dR, parallel.dR)
    assert serial.fallbacks == parallel.fallbacks


@pytest.mark.parametrize("bin_deg", [15.0, 10.0])
def test_error_vs_angle_points_sit_at_bin_centres(tmp_path, bin_deg):
    from sacpose.metrics import accuracy_curve, per_angle_bin
    errors, gt = np.array([1.0, 2.0, 3.0]), np.array([3.0, 12.0, 40.0])
    curves = {"m": (accuracy_curve(errors), per_angle_bin(errors, gt, bin_deg))}
    evaluate.write_plots("test", curves, tmp_path, bin_deg)
    import json
    centres = [row["gt_angle_deg"] for row in json.loads((tmp_path / "error_vs_angle_test.json").read_text())]
    edges = np.floor(gt / bin_deg) * bin_deg
    assert centres == sorted(set((edges + bin_deg / 2).tolist()))


def test_the_metrics_file_holds_headline_numbers_and_the_breakdown_goes_beside_it(packed, tmp_path):
    """dvc metrics show reads eval.json: per split and method only pairs, mAE, median, Acc@k."""
    import json

    from sacpose.checkpoint import save_model
    from tests.tiny import tiny_params_sections
    torch.manual_seed(0)
    save_model(tmp_path / "model.pt", SACPose(TINY, TINY_LOSS).eval(), tiny_params_sections())
    # each split its own baselines (evaluate.val_baselines: the default leaves SIFT to the test pairs)
    looks = {"appearance": {"parts": 0.5, "plain": 0.5}, "appearance_categories": ["alpha", "beta", "gamma"]}
    params = parse_params({"evaluate": {"baselines": ["identity", "canonical"], "val_baselines": ["identity"], "mesh_sets": []},
                           "meshes": looks})
    paths = evaluate.EvaluatePaths(packed["shards"], tmp_path / "model.pt", tmp_path / "eval.json",
                                   tmp_path / "headline.json", tmp_path / "breakdown.json", tmp_path / "predictions.parquet", tmp_path / "plots",
                                   tmp_path / "eval_sets")
    evaluate.run(params, paths)
    report, breakdown = json.loads(paths.metrics.read_text()), json.loads(paths.breakdown.read_text())
    assert set(report) == set(breakdown) == {"test", "val"}
    assert list(report["test"]) == ["sacpose", "identity", "canonical"] and list(report["val"]) == ["sacpose", "identity"]
    for split in report:
        assert list(report[split]) == list(breakdown[split])
        for method, summary in report[split].items():
            # the model's confidence is scored beside its errors (AUROC here, reliability bins in the breakdown)
            scored = ["auroc30"] if method == "sacpose" else []
            assert list(summary) == ["pairs", "mae_deg", "median_deg", "acc15", "acc30"] + scored
            assert set(breakdown[split][method]) == {"per_category", "per_angle_bin", "fallback_pairs", "per_look"} | (
                {"reliability30"} if scored else set())
            per_category = breakdown[split][method]["per_category"]
            assert sum(c["pairs"] for c in per_category.values()) == summary["pairs"]
    # the pairs per look the generator drew for each object (meshes.appearance): every pair counted once, its
    # error in its object's look
    import pyarrow.parquet as pq
    from pipeline.meshsets.procedural import object_look
    rows = [r for r in pq.read_table(paths.predictions).to_pylist() if r["method"] == "sacpose"]
    expected = {}
    for r in rows:
        look = object_look(0, r["object_id"], r["category"], params.meshes.appearance.as_dict(), ("alpha", "beta", "gamma"))
        expected.setdefault((r["split"], look), []).append(r["error_deg"])
    got = {(split, look): v for split in report for look, v in breakdown[split]["sacpose"]["per_look"].items()}
    assert set(got) == set(expected)
    for key, errors in expected.items():
        assert got[key]["pairs"] == len(errors) and got[key]["mae_deg"] == pytest.approx(np.mean(errors))
    assert {look for _, look in got} == {"parts", "plain"}
