"""Which per-pair signals predict the error: logistic fits on validation pairs, AUROC elsewhere.

    python -m research confidence --model models/sacpose.pt --val data/shards/val \
        --sets test=data/shards/test dev=data/eval_sets/dev_pybullet/test [--out probe.json]

For every pair the model's answers give: the spread of its test-time answers (what the calibrated
confidence reads today), the angle of the rotation it answers, and what the wSVD fit of the pass as given leaves
unexplained (its weighted residual; the keypoint confidence of the default model is constant).
Each feature set is fitted on ``--val-pairs`` evenly spaced validation pairs (as the train stage
fits its calibration) and scored by AUROC for "error < 30 deg" on every set.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from pipeline.pairs.loader import make_loader
from pipeline.stages.train import evenly_spaced
from sacpose.checkpoint import load_model
from sacpose.confidence import auroc
from sacpose.geometry import angular_error_deg
from sacpose.training import rotation_errors

FEATURE_SETS = {"spread": ("spread",), "residual": ("residual",), "spread+residual": ("spread", "residual"),
                "spread+angle": ("spread", "angle"), "spread+residual+angle": ("spread", "residual", "angle")}


def features(model, split_dir: Path, pairs: int) -> dict[str, np.ndarray]:
    loader = make_loader(split_dir, model.cfg.image_size, 16, augment=False, canonical=model.cfg.canonical_inplane,
                         rank=0, world_size=1)
    loader = torch.utils.data.DataLoader(torch.utils.data.Subset(loader.dataset, evenly_spaced(len(loader.dataset), pairs)),
                                         batch_size=16)
    scored = rotation_errors(model, loader, torch.device("cpu"))
    residuals = []
    for batch in loader:  # the pass as given once more, for what its wSVD fit leaves over
        out = model(batch["query"], batch["ref"], symmetric=False, reconstruct=False)
        residuals.append(fit_residual(out["points_query"], out["points_ref"], out["confidence"], out["dR"]))
    dR = torch.from_numpy(scored["dR_pred"])
    angle = angular_error_deg(torch.eye(3, dtype=dR.dtype).expand_as(dR), dR).numpy()
    return {"spread": np.log1p(scored["spread_deg"]), "keypoint_c": scored["confidence"], "angle": angle / 90.0,
            "residual": np.log(torch.cat(residuals).double().numpy() + 1e-6),
            "error_deg": scored["error_deg"]}


def fit_residual(x_q: torch.Tensor, x_r: torch.Tensor, weight: torch.Tensor, dR: torch.Tensor) -> torch.Tensor:
    """(B, P, 3) x 2, (B, P), (B, 3, 3) -> (B,) the weighted share of the reference points' spread about
    their centroid that the rotation leaves unexplained (0: every point where dR puts it)."""
    w = weight / weight.sum(-1, keepdim=True).clamp_min(1e-12)  # (B, P)
    q = x_q - (w[..., None] * x_q).sum(1, keepdim=True)  # (B, P, 3)
    r = x_r - (w[..., None] * x_r).sum(1, keepdim=True)
    moved = q @ dR.mT  # (B, P, 3) dR q
    return (w * (r - moved).square().sum(-1)).sum(-1) / (w * r.square().sum(-1)).sum(-1).clamp_min(1e-12)


def fit_logistic(X: np.ndarray, y: np.ndarray, ridge: float = 1e-3, iterations: int = 50) -> np.ndarray:
    X = np.concatenate([np.ones((len(X), 1)), X], axis=1)  # (P, 1 + F)
    w = np.zeros(X.shape[1])
    for _ in range(iterations):
        p = 1.0 / (1.0 + np.exp(-X @ w))
        step = np.linalg.solve((X * (p * (1 - p))[:, None]).T @ X + ridge * np.eye(len(w)), X.T @ (p - y) + ridge * w)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return w


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--val", type=Path, required=True)
    parser.add_argument("--val-pairs", type=int, default=1024)
    parser.add_argument("--sets", nargs="+", default=[], help="NAME=SPLIT_DIR of the sets to score")
    parser.add_argument("--set-pairs", type=int, default=0, help="evenly spaced pairs of each set; 0 = all")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    torch.set_grad_enabled(False)
    model, _ = load_model(args.model)
    val = features(model, args.val, args.val_pairs)
    sets = {name: features(model, Path(path), args.set_pairs) for name, path in (s.split("=", 1) for s in args.sets)}
    results = {}
    for label, names in FEATURE_SETS.items():
        w = fit_logistic(np.stack([val[n] for n in names], 1), (val["error_deg"] < 30).astype(np.float64))
        row = {"weights": [round(float(v), 4) for v in w]}
        for name, data in {"val": val, **sets}.items():
            logit = w[0] + np.stack([data[n] for n in names], 1) @ w[1:]
            row[name] = round(auroc(logit, data["error_deg"] < 30) or float("nan"), 4)
        results[label] = row
        print(label, row, flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0
