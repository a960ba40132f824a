"""Split a model's rotation error on a shard split into tilt (viewing direction) and in-plane parts.

    python scripts/decompose_errors.py models/sacpose.pt data/shards/test

The tilt error is the angle between the predicted and true image of the optical axis (dR e_z): an
in-plane turn about either camera's axis does not change it. `canonical` and a tilt-blind oracle
(the canonical turn followed by the best in-plane correction) put the numbers in context: no
method that ignores the out-of-plane rotation gets below the oracle's mean error.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from pipeline.evaluation.scoring import ground_truth, run_canonical, run_model, score
from pipeline.pairs.loader import PairDataset
from pipeline.params import load_params
from sacpose.checkpoint import load_model


def axis_angle_deg(dR_a: np.ndarray, dR_b: np.ndarray) -> np.ndarray:
    cos = np.clip((dR_a[:, :, 2] * dR_b[:, :, 2]).sum(-1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def best_inplane_error(dR_gt: np.ndarray, dR: np.ndarray, step_deg: float = 2.0) -> np.ndarray:
    """Smallest error over turns about the reference camera's axis applied to dR (tilt-only error)."""
    best = np.full(len(dR), np.inf)
    for t in np.radians(np.arange(0.0, 360.0, step_deg)):
        c, s = np.cos(t), np.sin(t)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        best = np.minimum(best, score(dR_gt, turn[None] @ dR))
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("split_dir")
    args = parser.parse_args()
    params = load_params()
    model, _ = load_model(args.model)
    dataset = PairDataset(args.split_dir, model.cfg.image_size, augment=False, seed=params.pack.seed)
    dR_gt = ground_truth(dataset)
    methods = {"sacpose": run_model(model, args.split_dir, params, torch.device("cpu")).dR,
               "canonical": run_canonical(dataset).dR}
    out = {}
    for name, dR in methods.items():
        dR = np.asarray(dR, dtype=np.float64)
        err, tilt, inplane_fixed = score(dR_gt, dR), axis_angle_deg(dR_gt, dR), best_inplane_error(dR_gt, dR)
        out[name] = {"mae_deg": float(err.mean()), "tilt_error_deg": float(tilt.mean()),
                     "mae_after_best_inplane_fix_deg": float(inplane_fixed.mean()),
                     "acc30_after_best_inplane_fix": float((inplane_fixed < 30).mean())}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
