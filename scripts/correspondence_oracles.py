"""Which half of the matching head limits a model: its monocular points or its matches?

    python scripts/correspondence_oracles.py models/sacpose.pt data/shards/test [--json out.json]

For a model with ``model.points=match`` it runs every pair of a split once (canonical frames, as
evaluate does) and solves the rotation again with parts of the model's output swapped for the
rendered truth (each cell's surface point from the depth, and the reference cell it really sees,
as L_geo and L_match are trained):

  model                     the model's dR (what evaluate scores)
  true_matches              the model's monocular points, matched by the truth (weights: matchable cells)
  true_points               the true surface points, matched by the model's soft matches
  true_both                 true points and true matches: the ceiling of the grid
  matchable_only            the model's points and matches, weighted by "has a true match" instead of c
  hard_matches              x^R = the arg-max matched reference cell's point (no soft average)
  ransac                    the best triplet hypothesis by confidence-weighted inliers (0.3), refined

and prints top-1 / top-3 match accuracy, the mean confidence on matchable and unmatchable cells
and the monocular points' mean error. The oracle rows are diagnostics, not methods: they read the
depth that a real photo does not have.
"""
from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import torch

from pipeline.pairs.loader import make_loader
from sacpose.checkpoint import load_model
from sacpose.geometry import angular_error_deg, weighted_svd_rotation
from sacpose.losses import match_targets
from sacpose.metrics import summarise_errors


def gather(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """points (B, K', 3), index (B, K) -> (B, K, 3)."""
    return points[torch.arange(points.shape[0])[:, None], index]


def ransac(x_q, x_r, conf, tau, triplets):
    """Kabsch on every keypoint triplet; the most confidence-weighted inliers wins, refined on them."""
    hyp = weighted_svd_rotation(x_q[:, triplets], x_r[:, triplets])  # (B, T, 3, 3)
    resid = (torch.einsum("btij,bkj->btki", hyp, x_q) - x_r[:, None]).norm(dim=-1)  # (B, T, K)
    inlier = (resid < tau).to(conf.dtype) * conf[:, None]
    best = inlier[torch.arange(len(x_q)), inlier.sum(-1).argmax(-1)]  # (B, K)
    return weighted_svd_rotation(x_q, x_r, best + 1e-6)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("split", type=Path)
    ap.add_argument("--radius", type=float, default=0.15, help="match radius (world units), as loss.match_radius")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.model)
    cfg = model.cfg
    if cfg.points != "match":
        raise SystemExit(f"{args.model}: model.points={cfg.points}; the oracles need points=match")
    loader = make_loader(args.split, cfg.image_size, 64, canonical=cfg.canonical_inplane, points_grid=cfg.points_grid)
    triplets = None
    errors: dict[str, list] = {}
    stats = {"matchable": 0, "top1": 0, "top3": 0, "conf_matchable": 0.0, "conf_unmatchable": 0.0,
             "unmatchable": 0, "point_error": 0.0, "on_object": 0}
    with torch.no_grad():
        for batch in loader:
            out = model(batch["query"], batch["ref"], symmetric=False, reconstruct=False)
            gt = batch["dR"].to(out["dR"].dtype)
            x_q, x_r, c, own, logits = (out[k] for k in ("points_query", "points_ref", "confidence",
                                                         "points_ref_own", "match_logits"))
            t_q, w_q, t_r, w_r = (batch[k] for k in ("query_points", "query_points_weight", "ref_points",
                                                     "ref_points_weight"))
            target = match_targets(t_q, w_q, t_r, w_r, gt, args.radius)  # (B, K) index or -1
            ok = target >= 0
            w_ok = ok.to(x_q.dtype) + 1e-6
            if triplets is None:
                triplets = torch.tensor(list(itertools.combinations(range(x_q.shape[1]), 3)))
                triplets = triplets[torch.randperm(len(triplets), generator=torch.Generator().manual_seed(0))[:2000]]
            hard = gather(own, logits.argmax(-1))
            rows = {
                "model": out["dR"],
                "true_matches": weighted_svd_rotation(x_q, gather(own, target.clamp_min(0)), w_ok),
                "true_points": weighted_svd_rotation(t_q, torch.softmax(logits, -1) @ t_r, w_q + 1e-6),
                "true_both": weighted_svd_rotation(t_q, gather(t_r, target.clamp_min(0)), w_ok),
                "matchable_only": weighted_svd_rotation(x_q, x_r, w_ok),
                "hard_matches": weighted_svd_rotation(x_q, hard, c),
                "ransac": ransac(x_q, x_r, c, 0.3, triplets),
            }
            for name, dR in rows.items():
                errors.setdefault(name, []).append(angular_error_deg(gt, dR))
            top3 = logits.topk(3, dim=-1).indices
            on_object = w_q > 0
            stats["matchable"] += int(ok.sum())
            stats["top1"] += int((top3[..., 0] == target)[ok].sum())
            stats["top3"] += int((top3 == target[..., None]).any(-1)[ok].sum())
            stats["conf_matchable"] += float(c[ok].sum())
            stats["conf_unmatchable"] += float(c[~ok & on_object].sum())
            stats["unmatchable"] += int((~ok & on_object).sum())
            stats["point_error"] += float(((x_q - t_q).norm(dim=-1) * on_object).sum())
            stats["on_object"] += int(on_object.sum())
    summary = {name: summarise_errors(torch.cat(v).numpy()) for name, v in errors.items()}
    report = {"grid": cfg.points_grid, "match_top1": stats["top1"] / max(1, stats["matchable"]),
              "match_top3": stats["top3"] / max(1, stats["matchable"]),
              "matchable_fraction": stats["matchable"] / max(1, stats["on_object"]),
              "confidence_matchable": stats["conf_matchable"] / max(1, stats["matchable"]),
              "confidence_unmatchable": stats["conf_unmatchable"] / max(1, stats["unmatchable"]),
              "point_error": stats["point_error"] / max(1, stats["on_object"]), "rows": summary}
    print(json.dumps({k: round(v, 4) for k, v in report.items() if k != "rows"}))
    for name, s in summary.items():
        print(f"{name:15s} mAE {s['mae_deg']:6.2f}  median {s['median_deg']:6.2f}  "
              f"Acc@15 {100 * s['acc15']:5.1f} %  Acc@30 {100 * s['acc30']:5.1f} %  ({s['pairs']} pairs)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
