"""Relative rotation of two images with a trained model.

    python -m sacpose.predict --model models/sacpose.pt --query Q.png --ref R.png \
        [--query-mask M.png] [--ref-mask M.png] [--out overlay.png] [--json]
    python -m sacpose.predict --model models/sacpose.pt --pairs pairs.csv [--out results.csv]

The object mask comes from the image's alpha channel, a mask file, or (neither) the whole
image. Images are cropped around the mask exactly as in training (``sacpose.preprocess``).
Prints dR (query camera -> reference camera, OpenCV axes) as a matrix, a quaternion
(w, x, y, z) and axis-angle in degrees, plus the mean keypoint confidence.
"""
from __future__ import annotations

import argparse
import csv
import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .checkpoint import CheckpointError, load_model
from .drawing import AXIS_COLOURS, draw_axes
from .geometry import matrix_to_axis_angle, matrix_to_quaternion
from .model import SACPose
from .preprocess import CANONICAL_MIN_STRENGTH, CanonicalTurn, canonical_turn_strength, prepare_view

log = logging.getLogger(__name__)


class InputError(ValueError):
    """An input image or mask that cannot be used, naming the file and the problem."""


@dataclass(frozen=True)
class Prediction:
    dR: np.ndarray          # (3, 3)
    # P(error < 30 deg) from the evidence of the model's answers (sacpose/confidence.py) where the
    # model file is calibrated, else the mean keypoint confidence in (0, 1); NaN without either
    confidence: float
    spread_deg: float = float("nan")  # how far the test-time answers scatter (NaN with one answer)

    def as_dict(self) -> dict:
        R = torch.from_numpy(self.dR)
        quaternion = matrix_to_quaternion(R).tolist()
        rotvec = matrix_to_axis_angle(R).numpy()
        angle = float(np.linalg.norm(rotvec))
        axis = (rotvec / angle).tolist() if angle > 1e-12 else [0.0, 0.0, 1.0]
        return {"dR": self.dR.tolist(), "quaternion_wxyz": quaternion, "axis": axis,
                "angle_deg": float(np.degrees(angle)), "confidence": self.confidence, "spread_deg": self.spread_deg}


def read_rgba(image_path: Path, mask_path: Path | None = None) -> np.ndarray:
    """(S, S, 4) uint8 RGBA on a square canvas: alpha from the mask file, the image's alpha, or all 255."""
    image_path = Path(image_path)
    if not image_path.is_file():
        raise InputError(f"{image_path}: file not found")
    image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(f"{image_path}: not a decodable image")
    if image.dtype != np.uint8:
        image = (image / (65535.0 if image.dtype == np.uint16 else image.max() or 1) * 255).astype(np.uint8)
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    alpha = image[..., 3] if image.shape[2] == 4 else None
    rgb = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2RGB)
    if mask_path is not None:
        mask_path = Path(mask_path)
        if not mask_path.is_file():
            raise InputError(f"{mask_path}: mask file not found")
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise InputError(f"{mask_path}: not a decodable mask image")
        if mask.shape != rgb.shape[:2]:
            raise InputError(f"{mask_path}: mask is {mask.shape[1]}x{mask.shape[0]}, image {image_path} is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        alpha = np.where(mask > 127, 255, 0).astype(np.uint8)
    if alpha is None:
        alpha = np.full(rgb.shape[:2], 255, dtype=np.uint8)
    if not (alpha > 127).any():
        raise InputError(f"{mask_path or image_path}: the mask has no foreground pixel")
    # The render convention is colour premultiplied on black: zero the background.
    rgb = (rgb.astype(np.uint16) * (alpha[..., None] > 127)).astype(np.uint8)
    h, w = alpha.shape
    side = max(h, w)
    canvas = np.zeros((side, side, 4), dtype=np.uint8)  # square: the crop is around the mask anyway
    canvas[:h, :w, :3], canvas[:h, :w, 3] = rgb, alpha
    return canvas


def model_inputs(rgba: np.ndarray, size: int, turn_deg: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    image, mask, _ = prepare_view(rgba, size, theta_deg=turn_deg)
    return image, mask


@torch.no_grad()
def predict(model: SACPose, query_rgba: np.ndarray, ref_rgba: np.ndarray) -> Prediction:
    """dR between the two images as given; a model with canonical_inplane sees them canonically turned."""
    size = model.cfg.image_size
    canonical = CanonicalTurn(model.cfg.canonical_inplane)  # the transform the loader applies in training
    turns = [canonical.turn_deg(rgba) for rgba in (query_rgba, ref_rgba)]
    if model.cfg.canonical_inplane:
        for name, rgba in (("query", query_rgba), ("reference", ref_rgba)):
            strength = canonical_turn_strength(rgba)
            if strength < CANONICAL_MIN_STRENGTH:
                log.warning("%s image: its shading barely shows which side is lit (canonical-turn strength %.3f < "
                            "%.2f); the model's in-plane turn assumes light from above and no camera roll, so "
                            "expect an in-plane error up to 180 deg", name, strength, CANONICAL_MIN_STRENGTH)
    query = model.inputs(*(t[None] for t in model_inputs(query_rgba, size, turns[0])))
    ref = model.inputs(*(t[None] for t in model_inputs(ref_rgba, size, turns[1])))
    out = model.estimate(query, ref)
    spread = float(out["spread_deg"][0]) if "spread_deg" in out else float("nan")
    if model.calibration is not None and all(name in out for name in model.calibration.evidence):
        confidence = float(model.calibration.probability({name: out[name].double().numpy()
                                                          for name in model.calibration.evidence})[0])
    else:
        confidence = float(out["confidence"].mean()) if "confidence" in out else float("nan")
    return Prediction(canonical.unfold(out["dR"][0].double().numpy(), *turns), confidence, spread)


def draw_overlay(query_rgba: np.ndarray, ref_rgba: np.ndarray, dR: np.ndarray, size: int = 224) -> np.ndarray:
    """Both crops side by side; on the reference its camera axes, on the query the same axes
    carried over by dR^T (x red, y green, z blue), so a correct dR shows the same 3D frame."""
    tiles = []
    for rgba, R in ((query_rgba, dR.T), (ref_rgba, np.eye(3))):
        image, _ = model_inputs(rgba, size)
        tile = np.ascontiguousarray((image.permute(1, 2, 0).numpy() * 255).astype(np.uint8))
        tiles.append(draw_axes(tile, R, AXIS_COLOURS))
    return np.concatenate(tiles, axis=1)


def _print_human(result: dict) -> None:
    print("dR (query camera -> reference camera):")
    for row in result["dR"]:
        print("  [" + ", ".join(f"{v: .6f}" for v in row) + "]")
    print("quaternion (w, x, y, z): " + ", ".join(f"{v:.6f}" for v in result["quaternion_wxyz"]))
    print(f"axis-angle: {result['angle_deg']:.2f} deg about [" + ", ".join(f"{v:.4f}" for v in result["axis"]) + "]")
    print(f"confidence: {result['confidence']:.3f} (P(error < 30 deg) where the model file is calibrated; "
          f"test-time answers spread {result['spread_deg']:.1f} deg)")


def run_pairs(model: SACPose, pairs_csv: Path, out_csv: Path | None) -> int:
    rows = []
    with Path(pairs_csv).open(newline="") as handle:
        reader = csv.DictReader(handle)
        if not {"query", "ref"} <= set(reader.fieldnames or ()):
            raise InputError(f"{pairs_csv}: needs columns query,ref (optional query_mask,ref_mask)")
        for row in reader:
            base = Path(pairs_csv).parent
            paths = {k: (base / row[k]) if row.get(k) else None for k in ("query", "ref", "query_mask", "ref_mask")}
            result = predict(model, read_rgba(paths["query"], paths["query_mask"]),
                             read_rgba(paths["ref"], paths["ref_mask"])).as_dict()
            rows.append({"query": row["query"], "ref": row["ref"],
                         **{f"dR{i}{j}": result["dR"][i][j] for i in range(3) for j in range(3)},
                         **dict(zip(("qw", "qx", "qy", "qz"), result["quaternion_wxyz"])),
                         "angle_deg": result["angle_deg"], "confidence": result["confidence"]})
    target = open(out_csv, "w", newline="") if out_csv else sys.stdout
    try:
        writer = csv.DictWriter(target, fieldnames=list(rows[0]) if rows else ["query", "ref"])
        writer.writeheader()
        writer.writerows(rows)
    finally:
        if out_csv:
            target.close()
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=Path("models/sacpose.pt"))
    parser.add_argument("--query", type=Path)
    parser.add_argument("--ref", type=Path)
    parser.add_argument("--query-mask", type=Path)
    parser.add_argument("--ref-mask", type=Path)
    parser.add_argument("--pairs", type=Path, help="CSV with query,ref[,query_mask,ref_mask] per row")
    parser.add_argument("--out", type=Path, help="overlay PNG (single pair) or results CSV (--pairs)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    if args.pairs is None and (args.query is None or args.ref is None):
        parser.error("give --query and --ref, or --pairs")
    try:
        model, _ = load_model(args.model)
        if args.pairs is not None:
            return run_pairs(model, args.pairs, args.out)
        query, ref = read_rgba(args.query, args.query_mask), read_rgba(args.ref, args.ref_mask)
        result = predict(model, query, ref).as_dict()
    except (CheckpointError, InputError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.out is not None:
        cv2.imwrite(str(args.out), cv2.cvtColor(draw_overlay(query, ref, np.asarray(result["dR"])), cv2.COLOR_RGB2BGR))
    if args.json:
        print(json.dumps(result))
    else:
        _print_human(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
