"""Test-time views of one model on a split: ``SACPose.estimate`` with each ``model.test_time_views``
(the pair as given; with the reference as query, inverted; and both mirrored left-right, unmirrored),
scored on the same pairs.

    python scripts/tta_probe.py MODEL data/shards/test [--batch 64] [--out probes/tta.json]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402
from sacpose.training import rotation_errors  # noqa: E402

VIEWS = ("given", "swap", "mirror_swap")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    model = load_model(args.model)[0]
    loader = make_loader(args.split_dir, model.cfg.image_size, args.batch, canonical=model.cfg.canonical_inplane)
    table = {}
    for views in VIEWS:
        start = time.perf_counter()
        scores = summarise_errors(rotation_errors(model, loader, torch.device("cpu"), views=views)["error_deg"])
        table[views] = {"mae_deg": scores["mae_deg"], "median_deg": scores["median_deg"], "acc15": scores["acc15"],
                        "acc30": scores["acc30"], "seconds": round(time.perf_counter() - start, 1)}
        print(f"{views:12s} mAE {scores['mae_deg']:.2f}  median {scores['median_deg']:.2f}  "
              f"Acc@30 {scores['acc30']:.3f}  Acc@15 {scores['acc15']:.3f}  {table[views]['seconds']} s", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"model": str(args.model), "split": str(args.split_dir), "views": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
