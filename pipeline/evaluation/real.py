"""Real photographs scored like the renders: the ``linemod`` and ``co3d`` sections of ``metrics/eval.json``.

    dvc exp run -S evaluate.linemod.root=/data/bop/lm      # or: python -m pipeline.stages.evaluate
    dvc exp run -S evaluate.co3d.root=/data/co3d

The photos' pairs are packed into the project's own shard format (``pipeline.pairs.shards``, in
a temporary folder), so the model, the canonical in-plane turn, the crop, the baselines
and the metrics are exactly those of the ``test`` split (``pipeline.stages.evaluate``,
``sacpose.preprocess``): nothing here crops, resizes or predicts by itself. What differs
from the renders is only what the shard holds:

- the stored image is the part of the photo the model crop reads (unturned and at the
  canonical turn; at any turn for fine-tuning), the photo's own background around the object
  (``background: keep``) or black (``black``, as ``sacpose.predict`` does with a mask file);
  alpha = the dataset's mask; an object boxed over MAX_BOX_PX is stored downscaled, K with it;
- the crop box: the square box around the dataset's ground-truth mask (LINEMOD's ``mask_visib``,
  whose box is BOP's ``bbox_visib``; CO3D's mask), after the model's canonical turn, exactly as in
  training and in ``sacpose.predict`` (boxing the turned ``bbox_obj`` corners instead would
  give a looser crop than any the model saw); SIFT boxes the mask too;
- K is each photo's own; a non-square photo sits on a square canvas at (0, 0), so K is unchanged;
- pairs are packed and scored one object (LINEMOD) or category (CO3D) at a time, so the
  temporary shards hold one group's photos;
- no fixed perturbation (no in-plane turn, no pasted background): a photo is scored as taken.

Protocols (docs/protocol.md): LINEMOD pairs two images of one object whose relative angle is
under ``max_pair_angle_deg`` once each camera's in-plane angle (the first ZXZ Euler angle)
is zeroed; ``pairs_per_object`` drawn from (seed, object); metrics per object, then their
mean over objects. CO3D pairs random distinct frames of each sequence (RelPose++),
``pairs_per_sequence`` from (seed, sequence); metrics over all pairs, and per category.
"""
from __future__ import annotations

import logging
import math
import tempfile
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import pyarrow as pa
import torch

from pipeline.params import Co3dConfig, LinemodConfig, Params
from pipeline.pairs.shards import PAIRS_SCHEMA, SCHEMAS, SHARD_SCHEMA_VERSION, VIEWS_SCHEMA, encode_rgba, schema_fingerprint, write_manifest, write_table
from sacpose.metrics import per_group, summarise_errors
from sacpose.geometry import rot_z
from sacpose.image_geometry import crop_transform, mask_outline
from sacpose.preprocess import CanonicalTurn
from pipeline.formats.real_views import RealDataError, RealView, unit_rng

log = logging.getLogger("pipeline.evaluation.real")
SHARD_LIMIT_BYTES = 256 * 2**20  # whole pairing units per shard; Arrow binary offsets are int32 (2 GiB)


# --- pair selection ---------------------------------------------------------------------------

def inplane_angle_deg(R: np.ndarray) -> np.ndarray:
    """The first ZXZ Euler angle a (...) of R = Rz(a) Rx(b) Rz(c): the camera's turn about its optical axis.

    R's last column is Rz(a) Rx(b) e_z = (sin a sin b, -cos a sin b, cos b), so a =
    atan2(R[0, 2], -R[1, 2]); looking straight along the model's z axis (sin b = 0) it is 0.
    """
    R = np.asarray(R, dtype=np.float64)
    return np.degrees(np.arctan2(R[..., 0, 2], -R[..., 1, 2]))


def zero_inplane(R: np.ndarray) -> np.ndarray:
    """Rz(-a) R = Rx(b) Rz(c) (..., 3, 3): the same viewing direction without the in-plane turn."""
    a = inplane_angle_deg(R)
    turn = rot_z(torch.as_tensor(np.radians(-np.asarray(a, dtype=np.float64)))).numpy()  # (..., 3, 3)
    return turn @ np.asarray(R, dtype=np.float64)


def pair_angles_deg(R: np.ndarray) -> np.ndarray:
    """(V, V) geodesic angles of R[r] R[q]^T, [q, r]."""
    dR = R[None, :] @ np.swapaxes(R, -1, -2)[:, None]  # [q, r] = R_r @ R_q^T
    return np.degrees(np.arccos(np.clip((np.trace(dR, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def draw(candidates: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` rows of ``candidates`` (all of them when fewer) drawn without replacement, in candidate order."""
    if len(candidates) <= n:
        return candidates
    return candidates[np.sort(rng.choice(len(candidates), size=n, replace=False))]


def linemod_pairs(R: np.ndarray, n: int, max_angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(P, 2) ordered [query, ref] pairs of distinct views whose in-plane-zeroed angle is below ``max_angle_deg``."""
    angles = pair_angles_deg(zero_inplane(R))
    ok = (angles < max_angle_deg) & ~np.eye(len(R), dtype=bool)
    return draw(np.argwhere(ok), n, rng)


def random_pairs(n_views: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """(P, 2) ordered [query, ref] pairs of distinct views, ``n`` of them (all when fewer exist)."""
    q, r = np.nonzero(~np.eye(n_views, dtype=bool))
    return draw(np.stack([q, r], axis=1), n, rng)


# --- the photos in the shard format -----------------------------------------------------------

def read_image(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise RealDataError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise RealDataError(f"{path}: not a readable mask")
    if mask.shape != shape:
        raise RealDataError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, its image {shape[1]}x{shape[0]}")
    return mask > 127


MAX_BOX_PX = 448  # a photo whose object box is larger is stored downscaled: twice the paper's 224 input


def downscale(rgb: np.ndarray, mask: np.ndarray, K: np.ndarray, box_side: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The photo, mask and K at a scale where the object's box is at most MAX_BOX_PX (unchanged if it is).

    Pixel corners scale with the image, so K' = diag(sx, sy, 1) K for the sizes cv2 resizes to.
    """
    if box_side <= MAX_BOX_PX:
        return rgb, mask, K
    h, w = mask.shape
    size = (max(1, round(w * MAX_BOX_PX / box_side)), max(1, round(h * MAX_BOX_PX / box_side)))
    rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    mask = cv2.resize(mask.astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA) >= 128
    return rgb, mask, np.diag([size[0] / w, size[1] / h, 1.0]) @ K


def read_region(outline: np.ndarray, image_size: int, principal: tuple[float, float], turns: Sequence[float],
                shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the photo pixels the square model crop reads at each of ``turns`` (clipped).

    The crop at a turn is ``crop_transform``'s square; its corners mapped back to the photo bound
    it (one pixel more for bilinear sampling).
    """
    corners = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [1.0, 1.0, 1.0]])
    points = [(np.linalg.inv(crop_transform(outline, 1, image_size, t, principal)) @ corners.T)[:2].T for t in turns]
    lo, hi = np.concatenate(points).min(axis=0), np.concatenate(points).max(axis=0)
    h, w = shape
    return (max(0, int(np.floor(lo[0])) - 1), max(0, int(np.floor(lo[1])) - 1),
            min(w, int(np.ceil(hi[0])) + 1), min(h, int(np.ceil(hi[1])) + 1))


def encode_photo(view: RealView, background: str, any_turn: bool = False) -> dict[str, Any]:
    """The view's row of the views table: the part of the photo the model crop reads, and its annotations.

    Stored: the pixels the crop reads unturned (identity, SIFT) and at the photo's canonical
    turn (a ``canonical_inplane`` model), or, with ``any_turn`` (training, whose augmentation
    turns by any angle), within the radius any turn can reach. With ``keep`` the photo's own
    background fills the crop's padding, so the region matters; with ``black`` it is black anyway.
    """
    rgb = read_image(view.rgb_path)
    mask = read_mask(view.mask_path, rgb.shape[:2])
    if not mask.any():
        raise RealDataError(f"{view.mask_path}: the mask has no object pixel")
    rows, cols = np.nonzero(mask)
    rgb, mask, K = downscale(rgb, mask, view.K, float(max(np.ptp(rows), np.ptp(cols)) + 1))
    if background == "black":
        rgb = rgb * mask[..., None].astype(np.uint8)
    alpha = mask.astype(np.uint8) * 255
    rgba = np.dstack([rgb, alpha])
    outline = mask_outline(alpha)  # the loader boxes it: unturned, that box is BOP's bbox_visib
    h, w = mask.shape
    principal = (float(K[0, 2]), float(K[1, 2]))
    if any_turn:
        # Turned, the mask lies within d/2 of the turned box centre (d = the box diagonal); the square
        # crop spans at most d/2 along the mask's long side and d along the padded one.
        lo, hi = outline.min(axis=0), outline.max(axis=0)
        centre, reach = (lo + hi) / 2, math.hypot(0.5, 1.0) * math.hypot(*(hi - lo)) + 2
        x0, y0 = (max(0, int(np.floor(c - reach))) for c in centre)
        x1, y1 = min(w, int(np.ceil(centre[0] + reach))), min(h, int(np.ceil(centre[1] + reach)))
    else:
        x0, y0, x1, y1 = read_region(outline, max(h, w), principal, (0.0, CanonicalTurn().turn_deg(rgba)), (h, w))
    return {"image_size": max(h, w), "x0": x0, "y0": y0, "rgba": encode_rgba(np.ascontiguousarray(rgba[y0:y1, x0:x1])),
            "R": view.R.reshape(-1).tolist(), "K": K.reshape(-1).tolist(),
            "cam_pos": np.asarray(view.cam_pos, dtype=np.float64).reshape(-1).tolist(),
            "mask_area": int(mask.sum()), "outline": outline.round().astype(np.int64).reshape(-1).tolist(),
            "depth": b""}


def pack_real(name: str, views: Sequence[RealView], pairs: dict[str, np.ndarray], out_dir: Path,
              background: str, first_pair_id: int = 0, any_turn: bool = False) -> dict[str, Any]:
    """Write ``pairs`` (unit -> (P, 2) indices into ``views``) as a packed split in ``out_dir``; its manifest.

    Each view used by a pair is stored once (:func:`encode_photo`); pairs carry no perturbation
    (no turn, no pasted background) and ids from ``first_pair_id`` on. Units are written whole,
    in sorted order, a shard closing past SHARD_LIMIT_BYTES.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    shards: list[dict] = []
    table_views, table_pairs = defaultdict(list), defaultdict(list)
    pair_id, size, counts = first_pair_id, 0, {"views": 0, "pairs": 0}

    def flush():
        nonlocal table_views, table_pairs, size
        if table_views:
            stem = f"shard-{len(shards):05d}"
            shards.append({"views": write_table(out_dir / f"{stem}.views.arrow", pa.table(table_views, schema=VIEWS_SCHEMA),
                                                VIEWS_SCHEMA),
                           "pairs": write_table(out_dir / f"{stem}.pairs.arrow", pa.table(table_pairs, schema=PAIRS_SCHEMA),
                                                PAIRS_SCHEMA)})
        table_views, table_pairs, size = defaultdict(list), defaultdict(list), 0

    for unit in sorted(pairs):
        chosen = pairs[unit]
        if not len(chosen):
            continue
        row_of, view_number = {}, {}
        for number, i in enumerate(np.unique(chosen)):
            row_of[int(i)], view_number[int(i)] = len(table_views["object_id"]), number
            encoded = encode_photo(views[i], background, any_turn)
            size += len(encoded["rgba"])
            for key, value in {"object_id": unit, "category": views[i].group, "view": number, **encoded}.items():
                table_views[key].append(value)
        for q, r in chosen:
            dR = views[r].R @ views[q].R.T
            angle = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
            row = {"pair_id": pair_id, "object_id": unit, "category": views[q].group, "query": row_of[int(q)],
                   "ref": row_of[int(r)], "query_view": view_number[int(q)], "ref_view": view_number[int(r)],
                   "dR": dR.reshape(-1).tolist(), "angle_deg": angle, "query_theta_deg": 0.0, "ref_theta_deg": 0.0,
                   "query_bg": 0, "ref_bg": 0, "query_bg_seed": 0, "ref_bg_seed": 0}
            for key, value in row.items():
                table_pairs[key].append(value)
            pair_id += 1
        counts["views"] += len(row_of)
        counts["pairs"] += len(chosen)
        if size > SHARD_LIMIT_BYTES:
            flush()
    flush()
    manifest = {"schema_version": SHARD_SCHEMA_VERSION, "split": name, "split_digest": "",
                "schemas": {kind: schema_fingerprint(schema) for kind, schema in SCHEMAS.items()},
                "categories": sorted({views[int(i)].group for c in pairs.values() for i in np.unique(c)}),
                "objects": sorted(u for u in pairs if len(pairs[u])),
                "counts": {**counts, "shards": len(shards)}, "shards": shards, "backgrounds": None}
    write_manifest(out_dir / "manifest.json", manifest)
    return manifest


# --- scoring ----------------------------------------------------------------------------------

def mean_over_groups(groups: dict[str, dict], thresholds: Sequence[float]) -> dict:
    """The protocol's average: each metric (mAE, median, Acc@k) per group, then their mean over groups."""
    scored = [g for g in groups.values() if g["pairs"]]
    keys = ["mae_deg", "median_deg"] + [k for k in scored[0] if k.startswith("acc")] if scored else []
    return {"pairs": int(sum(g["pairs"] for g in scored)), **{k: float(np.mean([g[k] for g in scored])) for k in keys}}


@dataclass
class Predicted:
    """Every method's predictions on one packed split of photos, with what identifies each pair."""

    pair_id: np.ndarray     # (P,)
    unit: list[str]         # object or sequence of each pair
    group: list[str]        # object or category of each pair
    dR_gt: np.ndarray       # (P, 3, 3)
    methods: dict           # method -> pipeline.evaluation.scoring.MethodResult


def predict_split(split_dir: Path, models: dict, params: Params, device) -> Predicted:
    """The model(s) and baselines on a packed split, through ``pipeline.stages.evaluate`` exactly as on the test split."""
    from pipeline.evaluation.scoring import predict_methods  # evaluate imports this module inside run(): no import cycle

    dataset, dR_gt, methods = predict_methods(split_dir, models, params, device)
    return Predicted(np.asarray(dataset.pairs["pair_id"]), list(dataset.pairs["object_id"]),
                     list(dataset.pairs["category"]), dR_gt, methods)


def summarise(name: str, parts: Sequence[Predicted], params: Params, per: str, average_over_groups: bool
              ) -> tuple[dict, list[dict]]:
    """{method: overall summary with per-``per`` rows} over all ``parts``, and the prediction rows."""
    from pipeline.evaluation.scoring import score

    thresholds = params.evaluate.thresholds_deg
    dR_gt = np.concatenate([p.dR_gt for p in parts])
    groups, units = sum((p.group for p in parts), []), sum((p.unit for p in parts), [])
    pair_ids = np.concatenate([p.pair_id for p in parts])
    gt_angle = score(np.broadcast_to(np.eye(3), dR_gt.shape).copy(), dR_gt)
    section, rows = {}, []
    for method in parts[0].methods:
        results = [p.methods[method] for p in parts]
        dR = np.concatenate([r.dR for r in results])
        confidence = None if results[0].confidence is None else np.concatenate([r.confidence for r in results])
        errors = score(dR_gt, dR)
        by_group = per_group(errors, groups, thresholds)
        overall = mean_over_groups(by_group, thresholds) if average_over_groups else summarise_errors(errors, thresholds)
        section[method] = {**overall, f"per_{per}": by_group, "fallback_pairs": int(sum(r.fallbacks for r in results))}
        log.info("%s %-9s pairs %d  mAE %.1f  Acc@15 %.3f  Acc@30 %.3f  (%.1f s)", name, method, overall["pairs"],
                 overall.get("mae_deg") or float("nan"), overall.get("acc15") or 0.0, overall.get("acc30") or 0.0,
                 sum(r.seconds for r in results))
        for i in range(len(dR_gt)):
            rows.append({"split": name, "method": method, "pair_id": int(pair_ids[i]), "object_id": units[i],
                         "category": groups[i], "dR_gt": dR_gt[i].reshape(-1).tolist(),
                         "dR_pred": np.asarray(dR[i]).reshape(-1).tolist(), "gt_angle_deg": float(gt_angle[i]),
                         "error_deg": float(errors[i]),
                         "confidence": None if confidence is None else float(confidence[i])})
    return section, rows


# --- the two datasets -------------------------------------------------------------------------

def linemod_views(cfg: LinemodConfig) -> tuple[list[RealView], dict]:
    """The instances of the configured objects as views, and what was read (for the section's protocol)."""
    from pipeline.formats.bop import object_label, read_bop, resolve_object_ids

    ids = resolve_object_ids(cfg.objects)
    label = {obj_id: object_label(name) for obj_id, name in zip(ids, cfg.objects)}
    read = read_bop(cfg.root, cfg.split, ids)
    views = [RealView(unit=label[i.obj_id], group=label[i.obj_id], rgb_path=i.rgb_path,
                      mask_path=i.mask_path, K=i.K, R=i.R, cam_pos=-i.R.T @ i.t_mm)
             for i in read.instances]
    return views, {"instances": len(views), "skipped": dict(sorted(read.skipped.items()))}


def linemod_pairs_by_object(views: Sequence[RealView], cfg: LinemodConfig) -> dict[str, np.ndarray]:
    """unit -> (P, 2) indices into ``views``: the paper's LINEMOD pairs of each object."""
    by_unit = _indices_by_unit(views)
    out = {}
    for unit, index in by_unit.items():
        R = np.stack([views[i].R for i in index])
        out[unit] = index[linemod_pairs(R, cfg.pairs_per_object, cfg.max_pair_angle_deg, unit_rng(cfg.seed, "linemod", unit))]
    return out


def co3d_pairs_by_sequence(views: Sequence[RealView], cfg: Co3dConfig) -> dict[str, np.ndarray]:
    """unit (sequence) -> (P, 2) indices into ``views``: RelPose++'s random frame pairs."""
    return {unit: index[random_pairs(len(index), cfg.pairs_per_sequence, unit_rng(cfg.seed, "co3d", unit))]
            for unit, index in _indices_by_unit(views).items()}


def _indices_by_unit(views: Sequence[RealView]) -> dict[str, np.ndarray]:
    by_unit: dict[str, list[int]] = defaultdict(list)
    for i, view in enumerate(views):
        by_unit[view.unit].append(i)
    return {u: np.asarray(v) for u, v in sorted(by_unit.items())}


def _section(name: str, views, pairs, background: str, models, params, device, per: str, average: bool,
             protocol: dict) -> tuple[dict, list[dict]]:
    """Pack and score one group (object or category) at a time: the temporary shards of the photos
    in use never exceed one group's."""
    parts, counts = [], {"views_scored": 0, "pairs": 0}
    for group in sorted({v.group for v in views}):
        chosen = {u: c for u, c in pairs.items() if len(c) and views[int(c[0, 0])].group == group}
        if not chosen:
            log.warning("%s: %s has no pair (fewer than two usable views within the protocol's limits)", name, group)
            protocol.setdefault("groups_without_pairs", []).append(group)
            continue
        with tempfile.TemporaryDirectory(prefix=f"sacpose-{name}-") as tmp:
            manifest = pack_real(name, views, chosen, Path(tmp), background, first_pair_id=counts["pairs"])
            parts.append(predict_split(Path(tmp), models, params, device))
        counts["views_scored"] += manifest["counts"]["views"]
        counts["pairs"] += manifest["counts"]["pairs"]
    if not parts:
        raise RealDataError(f"{name}: no pair to score (every object or sequence has fewer than two usable views)")
    section, rows = summarise(name, parts, params, per, average)
    return {"protocol": {**protocol, **counts}, **section}, rows


def linemod_section(cfg: LinemodConfig, models: dict, params: Params, device) -> tuple[dict, list[dict]]:
    views, read = linemod_views(cfg)
    pairs = linemod_pairs_by_object(views, cfg)
    protocol = {"dataset": "BOP", "root": str(cfg.root), "split": cfg.split, "objects": list(cfg.objects),
                "pairs_per_object": cfg.pairs_per_object, "max_pair_angle_deg": cfg.max_pair_angle_deg,
                "seed": cfg.seed, "background": cfg.background, "crop": "mask_visib box (bbox_visib)",
                "average": "per object, then the mean over objects", **read}
    return _section("linemod", views, pairs, cfg.background, models, params, device, "object", True, protocol)


def co3d_section(cfg: Co3dConfig, models: dict, params: Params, device) -> tuple[dict, list[dict]]:
    from pipeline.formats.co3d import read_co3d

    views, read = read_co3d(cfg.root, cfg.categories, cfg.sequences_per_category, cfg.seed)
    pairs = co3d_pairs_by_sequence(views, cfg)
    protocol = {"dataset": "CO3D v2", "root": str(cfg.root), "categories": list(cfg.categories),
                "pairs_per_sequence": cfg.pairs_per_sequence, "sequences_per_category": cfg.sequences_per_category,
                "seed": cfg.seed, "background": cfg.background, "crop": "mask box",
                "average": "over all pairs", **read}
    return _section("co3d", views, pairs, cfg.background, models, params, device, "category", False, protocol)


def real_sections(models: dict, params: Params, device) -> dict[str, tuple[dict, list[dict]]]:
    """{"linemod": (section, rows), "co3d": ...} for each dataset whose root is set; {} when none is."""
    out = {}
    if params.evaluate.linemod.root is not None:
        out["linemod"] = linemod_section(params.evaluate.linemod, models, params, device)
    if params.evaluate.co3d.root is not None:
        out["co3d"] = co3d_section(params.evaluate.co3d, models, params, device)
    return out

