"""Where the monocular points err: one trained model's per-cell points (``points=match``) against the
rendered surface points, per axis, and what each axis costs the rotation.

    python scripts/monocular_points.py MODEL data/shards/val [--batches 40] [--out probes/points_val.json]

On the pairs as given (no augmentation, the model's canonical turn), each image's own points x (the
pose head's MLP_mono, before any match) are compared with the surface points the loader traces from
the rendered depth (``points_grid``), both centred on their weighted centroid as the wSVD centres
them: mean absolute error and correlation per camera axis (x, y in the image plane, z the depth).
Then three points-only solves of the query's rotation, its own points against its true surface points
moved by the true dR (perfect matches, so only the points err): its own points; its own x, y with the
true z; its own x, y with z = 0.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.geometry import angular_error_deg, weighted_svd_rotation  # noqa: E402


def centred(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(B, M, 3) points less their w-weighted centroid."""
    return x - (x * w[..., None]).sum(1, keepdim=True) / w.sum(1, keepdim=True)[..., None].clamp_min(1e-6)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--batches", type=int, default=40, help="batches of 32 pairs")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    model = load_model(args.model)[0].eval()
    if model.cfg.points != "match":
        raise SystemExit(f"{args.model}: model.points={model.cfg.points}; this reads the match head's own points")
    loader = make_loader(args.split_dir, model.cfg.image_size, 32, augment=False,
                         canonical=model.cfg.canonical_inplane, points_grid=model.cfg.points_grid)
    abs_err, abs_target, corr, solves = [], [], [], {"own": [], "true_z": [], "zero_z": []}
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if i >= args.batches:
                break
            B = batch["query"].shape[0]
            out = model(batch["query"], batch["ref"], symmetric=True, reconstruct=False)
            own = out["points_ref_own"].roll(B, dims=0)  # (2B, M, 3): the swapped own points back to [q; r]
            target = torch.cat([batch["query_points"], batch["ref_points"]]).float()  # (2B, M, 3)
            w = torch.cat([batch["query_points_weight"], batch["ref_points_weight"]]).float()  # (2B, M)
            on = w > 0
            p, t = centred(own, w)[on], centred(target, w)[on]  # (n, 3)
            abs_err.append((p - t).abs().mean(0))
            abs_target.append(t.abs().mean(0))
            corr.append(torch.stack([torch.corrcoef(torch.stack([p[:, a], t[:, a]]))[0, 1] for a in range(3)]))
            dR = batch["dR"].float()
            moved = target[:B] @ dR.mT  # the query's true surface points in the reference's axes
            variants = {"own": own[:B].clone(), "true_z": own[:B].clone(), "zero_z": own[:B].clone()}
            variants["true_z"][..., 2] = target[:B, :, 2]
            variants["zero_z"][..., 2] = 0.0
            for name, points in variants.items():
                solves[name].append(angular_error_deg(weighted_svd_rotation(points, moved, w[:B], centre=True), dR))
    result = {"model": str(args.model), "split": str(args.split_dir),
              "pairs": int(sum(len(e) for e in solves["own"])),
              "mean_abs_error_xyz": torch.stack(abs_err).mean(0).tolist(),
              "mean_abs_target_xyz": torch.stack(abs_target).mean(0).tolist(),
              "correlation_xyz": torch.stack(corr).mean(0).tolist(),
              "points_only_mae_deg": {k: torch.cat(v).mean().item() for k, v in solves.items()}}
    print(json.dumps(result, indent=1))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
