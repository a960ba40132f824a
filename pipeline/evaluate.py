"""Stage ``evaluate``: the unseen-category scoreboard, model beside baselines on the same pairs.

    python -m pipeline.evaluate [--params params.yaml] --shards data/shards --model models/sacpose.pt \
        --metrics metrics/eval.json --breakdown metrics/eval_breakdown.json \
        --predictions metrics/predictions.parquet --plots metrics/plots

(dvc.yaml's command names every path.) For ``test`` (unseen categories) and ``val`` (seen
categories), for the model and every baseline in ``evaluate.baselines``: the headline numbers
(pairs, mAE, median, Acc@15, Acc@30) in ``--metrics`` (``{split: {method: summary}}``, what
``dvc metrics show`` prints; a further benchmark adds a section beside test and val); the
same per category and per ground-truth angle bin, and the pairs a baseline could not solve,
in ``--breakdown`` (same layout, not a DVC metric); per-pair predictions in ``--predictions``;
accuracy-vs-threshold and error-vs-angle plots under ``--plots`` (JSON for ``dvc plots``, PNG
for the README). With ``evaluate.linemod.root`` or ``evaluate.co3d.root`` set, also the
``linemod`` / ``co3d`` sections of real photographs (``pipeline.real_eval``), split the same way.
"""
from __future__ import annotations

import json
import logging
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from pipeline.cli import path_field, run_stage
from pipeline.loader import CANONICAL, PairDataset, make_loader
from pipeline.params import Params
from pipeline.shards import decode_view
from sacpose.baselines import SiftBaseline
from sacpose.geometry import angular_error_deg
from sacpose.metrics import accuracy_curve, per_angle_bin, per_group, summarise_errors
from sacpose.checkpoint import load_model
from sacpose.confidence import Calibration, auroc, reliability
from sacpose.model import SACPose
from sacpose.preprocess import fold_inplane, prepare_view
from sacpose.training import resolve_device, rotation_errors

log = logging.getLogger("pipeline.evaluate")
SECTIONS = ("evaluate", "pack", "train")  # the params sections this stage reads (dvc.yaml: its params)
SIFT_SIZE = 224  # SIFT gets the protocol's crop size, not the small model input: its best chance
SIFT_CHUNK = 64  # pairs per task of the SIFT processes
MODEL_NAME = "sacpose"


@dataclass(frozen=True)
class EvaluatePaths:
    """What the evaluate stage reads and writes (dvc.yaml's command passes each)."""

    shards: Path = path_field("packed splits: test/ and val/")
    model: Path = path_field("the trained model file")
    metrics: Path = path_field("eval.json to write: the headline numbers (the DVC metrics)")
    breakdown: Path = path_field("per-category and per-angle-bin numbers to write (not a DVC metric)")
    predictions: Path = path_field("per-pair predictions (parquet) to write")
    plots: Path = path_field("folder for the dvc plots JSON and PNGs")
    eval_sets: Path = path_field("packed extra mesh sets (stage eval_sets): <name>/test/")


@dataclass
class MethodResult:
    dR: np.ndarray                      # (P, 3, 3) predicted
    confidence: np.ndarray | None = None  # (P,) mean keypoint confidence
    fallbacks: int = 0                  # pairs a baseline could not solve (scored as identity)
    seconds: float = 0.0
    extra: dict = field(default_factory=dict)


def camera_rotations(dataset: PairDataset) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3, 3) x 2: each pair's query and reference camera rotations, their in-plane turns folded in."""
    R_q, R_r = np.empty((len(dataset), 3, 3)), np.empty((len(dataset), 3, 3))
    for i in range(len(dataset)):
        p_query, p_ref = dataset.perturbations(i)
        R_q[i] = fold_inplane(dataset.view_R[dataset.pairs["query"][i]], p_query.theta_deg)
        R_r[i] = fold_inplane(dataset.view_R[dataset.pairs["ref"][i]], p_ref.theta_deg)
    return R_q, R_r


def ground_truth(dataset: PairDataset) -> np.ndarray:
    """(P, 3, 3) dR of every pair, with the stored perturbations folded in (as the model sees it)."""
    R_q, R_r = camera_rotations(dataset)
    return R_r @ R_q.transpose(0, 2, 1)


def symmetry_breakdown(split_dir: Path, rows: list[dict], params: Params) -> dict:
    """Per method: the error up to each object's appearance symmetries (the set's ``symmetries.json``),
    over the set and per category, and how many objects have a symmetry."""
    from pipeline.symmetry import symmetric_error_deg

    symmetries = {k: np.asarray(v).reshape(-1, 3, 3) for k, v in
                  json.loads((split_dir.parent / "symmetries.json").read_text()).items()}
    dataset = PairDataset(split_dir, SIFT_SIZE, augment=False, seed=params.pack.seed)
    _, R_ref = camera_rotations(dataset)
    index = {int(pid): i for i, pid in enumerate(dataset.pairs["pair_id"])}
    thresholds = params.evaluate.thresholds_deg
    out = {"symmetric_objects": sum(len(s) > 1 for s in symmetries.values()), "objects": len(symmetries)}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        errors = np.array([symmetric_error_deg(np.reshape(r["dR_pred"], (3, 3)), np.reshape(r["dR_gt"], (3, 3)),
                                               R_ref[index[r["pair_id"]]], symmetries[r["object_id"]]) for r in mine])
        out[method] = {**summarise_errors(errors, thresholds),
                       "per_category": per_group(errors, [r["category"] for r in mine], thresholds)}
    return out


def sift_view(dataset: PairDataset, view: int, theta_deg: float):
    """uint8 crop (S, S, 3), mask (S, S) and the intrinsics of the crop for the folded camera.

    K is the view's own stored intrinsics (imported or real data need not share the render's).

    The crop transform T maps full-image pixels to crop pixels and includes the in-plane
    turn; since the turn is folded into R (R' = Rz R), the crop's intrinsics are
    T @ K @ Rz^T, which is again a pinhole K (scale and shift only).
    """
    rgba = decode_view(dataset.view_bytes(view))
    size = int(dataset.view_size[view])
    image, mask, transform = prepare_view(rgba, SIFT_SIZE, size, theta_deg, None,
                                          (dataset.view_x0[view], dataset.view_y0[view]))
    K = dataset.view_K[view]
    K_crop = transform @ K @ fold_inplane(np.eye(3), theta_deg).T
    rgb = (image.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    return rgb, mask[0].numpy() > 0.5, K_crop


def sift_pairs(dataset: PairDataset, seed: int, indices: Sequence[int]) -> tuple[np.ndarray, int]:
    """SIFT's dR (len(indices), 3, 3) for pairs ``indices`` and how many fell back to identity.
    RANSAC is seeded per pair, so any split of the pairs over processes gives the same answers."""
    cv2.setNumThreads(1)  # one pair at a time per process; the processes are the parallelism
    sift = SiftBaseline(seed=seed)
    dR, fallbacks = np.empty((len(indices), 3, 3)), 0
    for k, i in enumerate(indices):
        p_query, p_ref = dataset.perturbations(int(i))
        q, q_mask, K_q = sift_view(dataset, int(dataset.pairs["query"][i]), p_query.theta_deg)
        r, r_mask, K_r = sift_view(dataset, int(dataset.pairs["ref"][i]), p_ref.theta_deg)
        result = sift(q, r, K_q, K_r, q_mask, r_mask)
        dR[k], fallbacks = result.dR, fallbacks + result.fallback
    return dR, fallbacks


def run_sift(dataset: PairDataset, seed: int, workers: int = 0, solve=sift_pairs) -> MethodResult:
    """The SIFT baseline on every pair, over ``workers`` processes (0: one per core; 1: this one);
    ``solve(dataset, seed, indices)`` answers one chunk of pairs (module level, so it pickles)."""
    workers = min(workers or os.cpu_count() or 1, max(1, len(dataset) // SIFT_CHUNK))
    chunks = [c for c in np.array_split(np.arange(len(dataset)), max(1, len(dataset) // SIFT_CHUNK)) if len(c)]
    start, parts = time.perf_counter(), []
    bar = tqdm(total=len(dataset), desc=f"sift {dataset.split}", unit="pair", disable=None)
    if workers <= 1:
        for chunk in chunks:
            parts.append(solve(dataset, seed, chunk))
            bar.update(len(chunk))
    else:  # spawn: a forked child of a process that ran OpenCV's thread pool can deadlock
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            for chunk, part in zip(chunks, pool.map(solve, [dataset] * len(chunks), [seed] * len(chunks), chunks)):
                parts.append(part)
                bar.update(len(chunk))
    bar.close()
    dR = np.concatenate([p[0] for p in parts]) if parts else np.empty((0, 3, 3))
    return MethodResult(dR, fallbacks=sum(p[1] for p in parts), seconds=time.perf_counter() - start)


def run_model(model: SACPose, split_dir: Path, params: Params, device: torch.device,
              calibration: Calibration | None = None) -> MethodResult:
    loader = make_loader(split_dir, model.cfg.image_size, params.train.batch_size, workers=0, seed=params.pack.seed,
                         rank=0, world_size=1, canonical=model.cfg.canonical_inplane)
    start = time.perf_counter()
    result = rotation_errors(model, loader, device)
    # Align to the dataset's pair order by id, whatever order the loader yielded.
    position = {int(pid): i for i, pid in enumerate(loader.dataset.pairs["pair_id"])}
    order = np.argsort([position[int(pid)] for pid in result["pair_id"]], kind="stable")
    dR = result["dR_pred"][order]
    if model.cfg.canonical_inplane:  # the model saw canonically turned images: back to the images as given
        dR = np.stack([CANONICAL.unfold(dR[i], *loader.dataset.canonical_turns(i)) for i in range(len(dR))])
    # the reported confidence: P(error < 30 deg) from the answers' spread where the model file is
    # calibrated, else the mean keypoint confidence
    confidence = calibration.probability(result["spread_deg"]) if calibration is not None else result["confidence"]
    return MethodResult(dR, confidence=confidence[order], seconds=time.perf_counter() - start)


def run_canonical(dataset: PairDataset) -> MethodResult:
    """Identity between the canonically turned images: what the in-plane canonical pose alone recovers."""
    start = time.perf_counter()
    dR = np.stack([CANONICAL.unfold(np.eye(3), *dataset.canonical_turns(i)) for i in range(len(dataset))])
    return MethodResult(dR, seconds=time.perf_counter() - start)


def score(dR_gt: np.ndarray, dR_pred: np.ndarray) -> np.ndarray:
    return angular_error_deg(torch.from_numpy(dR_gt), torch.from_numpy(np.asarray(dR_pred, dtype=np.float64))).numpy()


def predict_methods(split_dir: Path, models: dict[str, SACPose], params: Params, device: torch.device,
                    baselines: Sequence[str] | None = None) -> tuple[PairDataset, np.ndarray, dict[str, MethodResult]]:
    """The split's pairs, their true dR and every model's and baseline's prediction (also for real photos).
    ``baselines``: the baselines to run; None = ``evaluate.baselines``."""
    baselines = params.evaluate.baselines if baselines is None else baselines
    # Only the pairs, poses and stored views are read here; each model's loader has its own input size.
    dataset = PairDataset(split_dir, SIFT_SIZE, augment=False, seed=params.pack.seed)
    dR_gt = ground_truth(dataset)
    methods: dict[str, MethodResult] = {}
    for method, model in models.items():
        methods[method] = run_model(model, split_dir, params, device, model.calibration)
    if "identity" in baselines:
        methods["identity"] = MethodResult(np.broadcast_to(np.eye(3), dR_gt.shape).copy())
    if "canonical" in baselines:
        methods["canonical"] = run_canonical(dataset)
    if "sift" in baselines:
        methods["sift"] = run_sift(dataset, params.evaluate.seed, params.evaluate.workers)
    return dataset, dR_gt, methods


def headline(summary: dict) -> dict:
    """What ``dvc metrics show`` prints of a summary: pairs, mAE, median and the accuracies."""
    return {k: v for k, v in summary.items() if k in ("pairs", "mae_deg", "median_deg") or k.startswith("acc")}


def evaluate_split(split_dir: Path, models: dict[str, SACPose], params: Params, device: torch.device,
                   baselines: Sequence[str] | None = None):
    dataset, dR_gt, methods = predict_methods(split_dir, models, params, device, baselines)
    name = dataset.split
    gt_angle = score(np.broadcast_to(np.eye(3), dR_gt.shape).copy(), dR_gt)
    thresholds = params.evaluate.thresholds_deg
    categories = dataset.pairs["category"]
    report, breakdown, curves, rows = {}, {}, {}, []
    for method, result in methods.items():
        log.info("%s %s: %d pairs in %.1f s", name, method, len(dR_gt), result.seconds)  # timing: log, not metrics
        errors = score(dR_gt, result.dR)
        report[method] = summarise_errors(errors, thresholds)
        confident = result.confidence is not None and np.isfinite(result.confidence).all()
        if confident:  # does the confidence predict the error?
            report[method]["auroc30"] = auroc(result.confidence, errors < 30.0)
        breakdown[method] = {"per_category": per_group(errors, categories, thresholds),
                             "per_angle_bin": per_angle_bin(errors, gt_angle, params.evaluate.angle_bin_deg, thresholds),
                             "fallback_pairs": result.fallbacks}
        if confident:
            breakdown[method]["reliability30"] = reliability(result.confidence, errors < 30.0)
        curves[method] = (accuracy_curve(errors), per_angle_bin(errors, gt_angle, params.evaluate.angle_bin_deg))
        for i in range(len(dataset)):
            rows.append({"split": name, "method": method, "pair_id": int(dataset.pairs["pair_id"][i]),
                         "object_id": dataset.pairs["object_id"][i], "category": categories[i],
                         "dR_gt": dR_gt[i].reshape(-1).tolist(), "dR_pred": np.asarray(result.dR[i]).reshape(-1).tolist(),
                         "gt_angle_deg": float(gt_angle[i]), "error_deg": float(errors[i]),
                         "confidence": None if result.confidence is None else float(result.confidence[i])})
    return report, breakdown, curves, rows


def write_plots(split: str, curves: dict, out_dir: Path, bin_deg: float) -> None:
    """JSON tables for ``dvc plots`` (one column per method) and a PNG of both plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = list(curves)
    accuracy = [{"threshold_deg": point["threshold_deg"], **{m: curves[m][0][i]["accuracy"] for m in methods}}
                for i, point in enumerate(curves[methods[0]][0])]
    bins = list(curves[methods[0]][1])
    by_angle = [{"gt_angle_deg": float(b.split("-")[0]) + bin_deg / 2,  # the bin's centre
                 **{m: curves[m][1][b]["mae_deg"] for m in methods}} for b in bins]
    (out_dir / f"accuracy_{split}.json").write_text(json.dumps(accuracy, indent=1))
    (out_dir / f"error_vs_angle_{split}.json").write_text(json.dumps(by_angle, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for m in methods:
        left.plot([p["threshold_deg"] for p in accuracy], [p[m] for p in accuracy], label=m)
        right.plot([p["gt_angle_deg"] for p in by_angle], [p[m] for p in by_angle], marker="o", label=m)
    left.set(xlabel="threshold (deg)", ylabel="accuracy", title=f"{split}: accuracy vs threshold", xlim=(0, 180))
    right.set(xlabel="ground-truth relative angle (deg)", ylabel="mean error (deg)", title=f"{split}: error vs angle")
    for axis in (left, right):
        axis.grid(alpha=0.3)
        axis.legend()
    fig.tight_layout()
    fig.savefig(out_dir / f"curves_{split}.png", dpi=100, metadata={"Software": None})
    plt.close(fig)


PREDICTIONS_SCHEMA = pa.schema([
    ("split", pa.string()), ("method", pa.string()), ("pair_id", pa.int64()), ("object_id", pa.string()),
    ("category", pa.string()), ("dR_gt", pa.list_(pa.float64(), 9)), ("dR_pred", pa.list_(pa.float64(), 9)),
    ("gt_angle_deg", pa.float64()), ("error_deg", pa.float64()), ("confidence", pa.float64()),
])


def run(params: Params, paths: EvaluatePaths) -> dict:
    device = resolve_device(params.train.device)
    models = {}
    named = [(MODEL_NAME, paths.model)] + [(Path(p).stem, Path(p)) for p in params.evaluate.compare_models]
    for name, path in named:
        if path.is_file():
            models[name], checkpoint = load_model(path, device)
            log.info("model %s: %s (split %s)", name, path, str(checkpoint.get("split_digest", "?"))[:12])
        else:
            log.warning("%s not found: %s is not scored", path, name)
    report, breakdown, rows = {}, {}, []
    for split in ("test", "val"):
        if not (paths.shards / split / "manifest.json").is_file():
            log.warning("no %s split packed; skipped", split)
            continue
        baselines = params.evaluate.baselines if split == "test" else params.evaluate.val_baselines
        report[split], breakdown[split], curves, split_rows = evaluate_split(paths.shards / split, models, params,
                                                                             device, baselines)
        rows += split_rows
        write_plots(split, curves, paths.plots, params.evaluate.angle_bin_deg)
        for method, summary in report[split].items():
            log.info("%s %-8s pairs %d  mAE %.1f  med %.1f  Acc@15 %.3f  Acc@30 %.3f", split, method,
                     summary["pairs"], summary["mae_deg"] or float("nan"), summary["median_deg"] or float("nan"),
                     summary["acc15"] or 0.0, summary["acc30"] or 0.0)
    for spec in params.evaluate.mesh_sets:  # the extra mesh sets: every pair a test pair of that set
        split_dir = paths.eval_sets / spec.name / "test"
        if not (split_dir / "manifest.json").is_file():
            raise SystemExit(f"{split_dir}: evaluate.mesh_sets {spec.name} is not packed (run the eval_sets stage)")
        report[spec.name], breakdown[spec.name], curves, set_rows = evaluate_split(
            split_dir, models, params, device, params.evaluate.val_baselines)
        rows += [{**row, "split": spec.name} for row in set_rows]
        if (split_dir.parent / "symmetries.json").is_file():  # the error up to symmetries beside the plain one
            breakdown[spec.name]["up_to_symmetry"] = symmetric = symmetry_breakdown(split_dir, set_rows, params)
            for method in report[spec.name]:
                report[spec.name][method]["mae_sym_deg"] = symmetric[method]["mae_deg"]
        write_plots(spec.name, curves, paths.plots, params.evaluate.angle_bin_deg)
        for method, summary in report[spec.name].items():
            log.info("%s %-8s pairs %d  mAE %.1f  Acc@30 %.3f", spec.name, method, summary["pairs"],
                     summary["mae_deg"] or float("nan"), summary["acc30"] or 0.0)
    from pipeline.real_eval import real_sections  # it scores with this module's functions: imported here, no cycle
    for section, (methods, section_rows) in real_sections(models, params, device).items():  # {} unless a root is set
        report[section] = {method: headline(summary) for method, summary in methods.items() if method != "protocol"}
        breakdown[section] = {method: {k: v for k, v in summary.items() if k not in report[section].get(method, {})}
                              for method, summary in methods.items()}
        rows += section_rows
    for path in (paths.metrics, paths.breakdown, paths.predictions):
        path.parent.mkdir(parents=True, exist_ok=True)
    paths.metrics.write_text(json.dumps(report, indent=1, sort_keys=False))
    paths.breakdown.write_text(json.dumps(breakdown, indent=1, sort_keys=False))
    pq.write_table(pa.Table.from_pylist(rows, schema=PREDICTIONS_SCHEMA), paths.predictions)
    return report


def main(argv=None) -> int:
    return run_stage(__doc__.splitlines()[0], EvaluatePaths, SECTIONS, run, log, argv)


if __name__ == "__main__":
    sys.exit(main())
