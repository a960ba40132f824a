"""Where a points=match model's matches lie in the image, against where the true ones do.

For every query cell that sees a surface point the reference also sees (the rendered truth,
``sacpose.losses.match_targets``), the image distance (u, v units) from the query cell to its
true reference cell and to the model's arg-max match, and how often either is the same cell.
Predicted matches closer than the true ones are a prior on small motions that the matcher
learned (from the cell position code, RoPE across the images, the keypoint encoder).

    python scripts/match_positions.py models/sacpose.pt data/shards/test [--batches 16] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from pipeline.pairs.loader import make_loader
from sacpose.checkpoint import load_model
from sacpose.losses import match_targets


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("split", type=Path)
    ap.add_argument("--batches", type=int, default=16, help="batches of 64 pairs to read (0: all)")
    ap.add_argument("--radius", type=float, default=0.15, help="match radius (world units), as loss.match_radius")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.model)
    cfg = model.cfg
    if cfg.points != "match" or not cfg.match_grid:
        raise SystemExit(f"{args.model}: needs model.points=match on a match_grid (got {cfg.points}, {cfg.match_grid})")
    loader = make_loader(args.split, cfg.image_size, 64, canonical=cfg.canonical_inplane, points_grid=cfg.points_grid)
    uv = model.fine.uv  # (M, 2) cell centres
    sums = dict(cells=0, true_distance=0.0, predicted_distance=0.0, true_same=0, predicted_same=0, correct=0)
    with torch.no_grad():
        for index, batch in enumerate(loader):
            if args.batches and index >= args.batches:
                break
            out = model(batch["query"], batch["ref"], symmetric=False, reconstruct=False)
            target = match_targets(batch["query_points"], batch["query_points_weight"], batch["ref_points"],
                                   batch["ref_points_weight"], batch["dR"].to(out["dR"].dtype), args.radius)  # (B, M)
            matchable = target >= 0
            predicted = out["match_logits"].argmax(-1)  # (B, M)
            own = torch.arange(uv.shape[0]).expand_as(target)  # (B, M) each query cell's own index
            sums["cells"] += int(matchable.sum())
            sums["true_distance"] += float((uv[target.clamp_min(0)] - uv[own]).norm(dim=-1)[matchable].sum())
            sums["predicted_distance"] += float((uv[predicted] - uv[own]).norm(dim=-1)[matchable].sum())
            sums["true_same"] += int((target == own)[matchable].sum())
            sums["predicted_same"] += int((predicted == own)[matchable].sum())
            sums["correct"] += int((predicted == target)[matchable].sum())
    n = max(1, sums["cells"])
    report = {"matchable_cells": sums["cells"], "true_match_distance": sums["true_distance"] / n,
              "predicted_match_distance": sums["predicted_distance"] / n, "true_match_same_cell": sums["true_same"] / n,
              "predicted_match_same_cell": sums["predicted_same"] / n, "top1": sums["correct"] / n}
    print(json.dumps(report, indent=1))
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
