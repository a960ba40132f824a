"""The ceiling of model.points=match: wSVD over perfect monocular points and perfect patch matches.

    python scripts/match_ceiling.py data/shards/test --grid 4

Each query patch's rendered surface point is matched to the nearest reference patch point
(``sacpose.losses.match_targets``, as L_match is supervised) and dR = wSVD over those pairs.
What a model that learned monocular shape and matching perfectly would score on these pairs.
"""
from __future__ import annotations

import argparse

import numpy as np

from pipeline.pairs.loader import PairDataset
from sacpose.geometry import angular_error_deg, weighted_svd_rotation
from sacpose.losses import match_targets


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("split_dir")
    parser.add_argument("--grid", type=int, default=4, help="patches per side (model.image_size / patch_size)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--radius", type=float, default=0.15, help="loss.match_radius")
    args = parser.parse_args()
    ds = PairDataset(args.split_dir, args.image_size, canonical=True, points_grid=args.grid, augment=False)
    errors, matched = [], []
    for i in range(len(ds)):
        s = ds[i]
        q, wq, r, wr, dR = (s[k][None] for k in ("query_points", "query_points_weight", "ref_points",
                                                 "ref_points_weight", "dR"))
        j = match_targets(q, wq, r, wr, dR, args.radius)[0]
        ok = j >= 0
        matched.append(float(ok.float().mean()))
        if ok.sum() >= 3:
            errors.append(float(angular_error_deg(weighted_svd_rotation(q[0][ok], r[0][j[ok]])[None], dR)))
    e = np.array(errors)
    print(f"{args.split_dir} grid {args.grid}: {len(e)} of {len(ds)} pairs with 3+ matches; mAE {e.mean():.1f} deg, "
          f"median {np.median(e):.1f}, Acc@15 {np.mean(e < 15):.1%}, Acc@30 {np.mean(e < 30):.1%}; "
          f"{np.mean(matched):.0%} of query patches matched")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
