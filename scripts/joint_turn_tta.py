"""Test-time joint in-plane turns: both images of a pair turned on screen by the same small angle
after their canonical turns, the answers unfolded and averaged with the model's own test-time views.

Turning both images by theta rolls both cameras alike: dR' = Rz(-theta) dR Rz(theta), so each
turned pair gives a further answer dR = Rz(theta) dR' Rz(-theta) (``unfold_turns``). Unlike the
turned-query hypotheses of ``inplane_hypotheses.py`` the relative in-plane turn is unchanged, so a
turned pair is (nearly) as easy as the given one.

    python scripts/joint_turn_tta.py MODEL data/shards/test [--angles 0 15 -15 30 -30] [--out X.json]

``--turn query`` turns the query alone (the reference stays canonical): its camera rolls, R' = Rz(-theta) R
(``fold_inplane``), so dR' = dR Rz(theta) and the answer unfolds as dR' Rz(theta)^T. ``--padding border``
repeats the edge pixels instead of black; ``--turn-views`` gives the turned pairs other test-time views.

    python scripts/joint_turn_tta.py MODEL data/shards/test --turn query --padding border --angles 0 10 -10 20 -20
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.geometry import angular_error_deg, chordal_mean, rot_z  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402
from sacpose.preprocess import image_to_float  # noqa: E402


def turn_images(images: torch.Tensor, theta_deg: float, padding: str = "zeros") -> torch.Tensor:
    """(B, 3, S, S) turned counter-clockwise on screen by theta about the centre (outside: black, or the
    edge pixels with ``padding="border"``); at 90 deg ``torch.rot90(images, 1, dims=(-2, -1))``."""
    t = math.radians(theta_deg)
    c, s = math.cos(t), math.sin(t)
    # affine_grid maps output to input coordinates: the inverse of the on-screen turn [[c, s], [-s, c]]
    affine = torch.tensor([[c, -s, 0.0], [s, c, 0.0]], dtype=images.dtype).expand(len(images), 2, 3)
    grid = F.affine_grid(affine, list(images.shape), align_corners=False)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode=padding, align_corners=False)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--angles", type=float, nargs="+", default=[0.0, 15.0, -15.0, 30.0, -30.0])
    parser.add_argument("--turn", choices=("both", "query"), default="both", help="which images are turned")
    parser.add_argument("--padding", choices=("zeros", "border"), default="zeros")
    parser.add_argument("--turn-views", choices=("given", "swap", "mirror_swap"), default=None,
                        help="test-time views of the turned pairs (default the model's); the angle 0 keeps the model's")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    model = load_model(args.model)[0].eval()
    loader = make_loader(args.split_dir, model.cfg.image_size, args.batch, canonical=model.cfg.canonical_inplane)
    answers = {a: [] for a in args.angles}  # angle -> [(B, 3, 3)]
    truth = []
    start = time.perf_counter()
    for batch in loader:
        query, ref = image_to_float(batch["query"]), image_to_float(batch["ref"])
        truth.append(batch["dR"].double())
        for angle in args.angles:
            turned_query = turn_images(query, angle, args.padding) if angle else query
            turned_ref = turn_images(ref, angle, args.padding) if angle and args.turn == "both" else ref
            views = args.turn_views if angle else None
            dR_turned = model.estimate(turned_query, turned_ref, views)["dR"].double()
            rz = rot_z(torch.tensor(math.radians(angle), dtype=torch.float64))
            answers[angle].append(rz @ dR_turned @ rz.mT if args.turn == "both" else dR_turned @ rz.mT)
    truth = torch.cat(truth)
    table = {}
    stacked = {a: torch.cat(v) for a, v in answers.items()}
    for angle, dR in stacked.items():
        table[f"turn {angle:+.0f}"] = summarise_errors(angular_error_deg(truth, dR).numpy())
    for k in range(2, len(args.angles) + 1):
        chosen = args.angles[:k]
        mean = chordal_mean(torch.stack([stacked[a] for a in chosen]))
        table["mean of " + " ".join(f"{a:+.0f}" for a in chosen)] = summarise_errors(angular_error_deg(truth, mean).numpy())
    for name, s in table.items():
        print(f"{name:32s} mAE {s['mae_deg']:.2f}  median {s['median_deg']:.2f}  Acc@30 {s['acc30']:.3f}  Acc@15 {s['acc15']:.3f}")
    print(f"{time.perf_counter() - start:.0f} s")
    if args.out:
        args.out.write_text(json.dumps({"model": str(args.model), "split": str(args.split_dir), "angles": args.angles,
                                        "turn": args.turn, "padding": args.padding, "turn_views": args.turn_views,
                                        "table": table}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
