"""Scoring methods on packed pairs: the model (its test-time answers and confidence), the canonical
and identity baselines and SIFT, per split, with breakdowns per category, angle and symmetry."""
from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from pipeline.pairs.loader import CANONICAL, PairDataset, make_loader
from pipeline.pairs.shards import decode_view
from pipeline.meshsets.procedural import object_look
from pipeline.params import MeshesConfig, Params
from sacpose.baselines import SiftBaseline
from sacpose.confidence import Calibration, auroc, reliability
from sacpose.geometry import angular_error_deg
from sacpose.metrics import accuracy_curve, per_angle_bin, per_group, summarise_errors
from sacpose.model import SACPose
from sacpose.preprocess import fold_inplane, prepare_view
from sacpose.training import rotation_errors

log = logging.getLogger("pipeline.stages.evaluate")


SIFT_SIZE = 224  # SIFT gets the protocol's crop size, not the small model input: its best chance


SIFT_CHUNK = 64  # pairs per task of the SIFT processes


MODEL_NAME = "sacpose"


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
    from pipeline.meshsets.symmetry import symmetric_error_deg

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


def per_look(rows: list[dict], meshes: MeshesConfig, thresholds: Sequence[float]) -> dict:
    """Per method, the embedded set's pairs per appearance mode its generator drew (parts, plain, ...): how
    the model does on plain or textured objects of the training families, from the validation pairs alone."""
    looks = {}
    for row in rows:
        if row["object_id"] not in looks:
            looks[row["object_id"]] = object_look(meshes.seed, row["object_id"], row["category"],
                                                  meshes.appearance.as_dict(), meshes.appearance_categories)
    out = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        out[method] = per_group(np.array([r["error_deg"] for r in mine]), [looks[r["object_id"]] for r in mine],
                                thresholds)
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
    # the reported confidence: P(error < 30 deg) from the answers' evidence where the model file is
    # calibrated, else the mean keypoint confidence
    confidence = calibration.probability(result) if calibration is not None else result["confidence"]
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


def at_a_glance(report: dict) -> dict:
    """What ``dvc metrics show`` prints: per section the model's mAE (Acc@30 on the unseen test pairs)
    and its gain over ``canonical`` on the same pairs, so the table fits a terminal line."""
    glance = {}
    for section, methods in report.items():
        model = methods.get(MODEL_NAME)
        if not model or model.get("mae_deg") is None:
            continue
        glance[section] = {"mae": round(model["mae_deg"], 2)}
        if section == "test":
            glance[section]["acc30"] = round(model["acc30"], 4)
        canonical = methods.get("canonical", {}).get("mae_deg")
        if canonical is not None and section != "val":
            glance[section]["gain"] = round(canonical - model["mae_deg"], 2)
    return glance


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
