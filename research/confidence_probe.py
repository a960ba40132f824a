"""Which evidence of the model's answers predicts the error: logistic fits on validation pairs, AUROC elsewhere.

    python -m research confidence --model models/sacpose.pt --val data/shards/val \
        --sets test=data/shards/test dev=data/eval_sets/dev_pybullet/test [--out probe.json]

For every pair the model's answers give the evidence the calibrated confidence reads
(sacpose/confidence.py): the spread of its test-time answers, what one rotation leaves unexplained of
the matched points (the fit residual) and how mutual the matches are (the match peak). Each subset of
those features is fitted on ``--val-pairs`` evenly spaced validation pairs (as the train stage fits
the calibration) and scored by AUROC for "error < 30 deg" on every set.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from pipeline.pairs.loader import make_loader
from pipeline.stages.train import evenly_spaced
from sacpose.checkpoint import load_model
from sacpose.confidence import auroc, fit_calibration
from sacpose.training import rotation_errors

FEATURE_SETS = {"spread": ("log_spread",), "residual": ("log_fit_residual",), "peak": ("match_peak",),
                "spread+residual": ("log_spread", "log_fit_residual"),
                "spread+residual+peak": ("log_spread", "log_fit_residual", "match_peak")}


def evidence(model, split_dir: Path, pairs: int) -> dict[str, np.ndarray]:
    """The errors and the evidence of ``pairs`` evenly spaced pairs of a split (0: all)."""
    loader = make_loader(split_dir, model.cfg.image_size, 16, augment=False, canonical=model.cfg.canonical_inplane,
                         rank=0, world_size=1)
    subset = torch.utils.data.Subset(loader.dataset, evenly_spaced(len(loader.dataset), pairs))
    return rotation_errors(model, torch.utils.data.DataLoader(subset, batch_size=16), torch.device("cpu"))


def compare(val: Mapping[str, np.ndarray], sets: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, dict]:
    """Per feature set: the weights fitted on ``val`` and the AUROC on val and on every set."""
    results = {}
    for label, names in FEATURE_SETS.items():
        calibration = fit_calibration(val, val["error_deg"], names)
        row: dict = {"weights": [round(w, 4) for w in calibration.weights]}
        for name, data in {"val": val, **sets}.items():
            row[name] = round(auroc(calibration.probability(data), data["error_deg"] < 30) or float("nan"), 4)
        results[label] = row
    return results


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
    val = evidence(model, args.val, args.val_pairs)
    sets = {name: evidence(model, Path(path), args.set_pairs) for name, path in (s.split("=", 1) for s in args.sets)}
    results = compare(val, sets)
    for label, row in results.items():
        print(label, row, flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0
