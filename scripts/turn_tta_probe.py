"""Test-time in-plane turns: the query also turned by small angles after its canonical turn, each answer
turned back, and the chordal mean of all of them. No training.

    python scripts/turn_tta_probe.py MODEL data/shards/test [--angles 0,10,-10,20,-20] [--turn-views swap] [--out J]

Each turn is one more call of ``SACPose.estimate`` (the model's test-time views each), so five angles
cost five times the model's evaluation. The query turned counter-clockwise on screen by ``a`` has
R' = Rz(-a) R (``sacpose.preprocess.fold_inplane``), so its answer dR' = dR Rz(a), and dR = dR' Rz(a)^T.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.geometry import angular_error_deg, chordal_mean, rot_z  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402
from sacpose.preprocess import image_to_float  # noqa: E402


def turn_counter_clockwise(images: torch.Tensor, degrees: float) -> torch.Tensor:
    """(B, 3, S, S) float images turned counter-clockwise on screen about their centre (bilinear, the
    border pixel beyond the edge): at 90 deg this is ``torch.rot90(images, 1, dims=(-2, -1))``."""
    t = math.radians(-degrees)  # affine_grid maps output to input coordinates
    c, s = math.cos(t), math.sin(t)
    theta = torch.tensor([[c, s, 0.0], [-s, c, 0.0]], dtype=images.dtype).expand(len(images), 2, 3)
    grid = F.affine_grid(theta, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, align_corners=False, padding_mode="border")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--angles", default="0,10,-10,20,-20", help="query turns in degrees, counter-clockwise")
    parser.add_argument("--turn-views", default=None, choices=("given", "swap", "mirror_swap"),
                        help="test-time views of the turned queries (default the model's); the turn 0 keeps the model's")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    angles = [float(a) for a in args.angles.split(",")]
    model = load_model(args.model)[0].eval()
    loader = make_loader(args.split_dir, model.cfg.image_size, 64, canonical=model.cfg.canonical_inplane)
    errors: dict[str, list[torch.Tensor]] = {str(a): [] for a in angles} | {"mean": []}
    with torch.no_grad():
        for batch in loader:
            dR_gt = batch["dR"].double()
            query = image_to_float(batch["query"])
            answers = []
            for a in angles:
                turned = turn_counter_clockwise(query, a) if a else query
                undo = rot_z(torch.full((len(dR_gt),), math.radians(a), dtype=torch.float64)).mT
                views = args.turn_views if a else None
                answers.append(model.estimate(turned, batch["ref"], views)["dR"].double() @ undo)  # (B, 3, 3)
                errors[str(a)].append(angular_error_deg(dR_gt, answers[-1]))
            errors["mean"].append(angular_error_deg(dR_gt, chordal_mean(torch.stack(answers))))
    table = {}
    for name, parts in errors.items():
        s = summarise_errors(torch.cat(parts).numpy())
        table[name] = {k: s[k] for k in ("mae_deg", "median_deg", "acc15", "acc30")}
        print(f"{name:6s} mAE {s['mae_deg']:.2f}  median {s['median_deg']:.2f}  Acc@15 {s['acc15']:.3f}  "
              f"Acc@30 {s['acc30']:.3f}", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"model": str(args.model), "split": str(args.split_dir), "angles": angles,
                                        "turn_views": args.turn_views,
                                        "scores": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
