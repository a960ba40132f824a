"""Two-view triangulation at inference (``model.triangulate_iters``, ``model.triangulate_prior``) on one
trained model's matches: each setting replaces the two in the pose head and scores the same pairs with the
model's test-time views (``--views`` to override), so the setting is chosen on validation and read on test.

    python scripts/triangulate_probe.py MODEL data/shards/val [--settings 0:0.1 1:0.1 2:0.1 2:0.03]
        [--views mirror_swap] [--out probes/triangulate_val.json]

A setting ``ITERS:PRIOR``; ``0:...`` is the model's wSVD alone.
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


def parse_setting(text: str) -> tuple[int, float]:
    iters, prior = text.split(":")
    return int(iters), float(prior)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--settings", nargs="+", type=parse_setting,
                        default=[(0, 0.1), (1, 0.1), (2, 0.1), (2, 0.03), (2, 0.3), (3, 0.1)])
    parser.add_argument("--views", default=None, help="test-time views (default: the model's own)")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = load_model(args.model)[0]
    head = model.pose_head
    if not hasattr(head, "triangulate_iters"):
        raise SystemExit(f"{args.model}: its pose head ({type(head).__name__}) has no triangulation (model.points=match)")
    loader = make_loader(args.split_dir, model.cfg.image_size, args.batch, canonical=model.cfg.canonical_inplane)
    rows = []
    for iters, prior in args.settings:
        head.triangulate_iters, head.triangulate_prior = iters, prior
        start = time.perf_counter()
        scores = summarise_errors(rotation_errors(model, loader, torch.device("cpu"), views=args.views)["error_deg"])
        rows.append({"triangulate_iters": iters, "triangulate_prior": prior, "pairs": scores["pairs"],
                     **{k: scores[k] for k in ("mae_deg", "median_deg", "acc15", "acc30")},
                     "seconds": round(time.perf_counter() - start, 1)})
        print(f"iters {iters} prior {prior:g}: mAE {scores['mae_deg']:.2f}  median {scores['median_deg']:.2f}  "
              f"Acc@15 {scores['acc15']:.3f}  Acc@30 {scores['acc30']:.3f}  {rows[-1]['seconds']} s", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"model": str(args.model), "split": str(args.split_dir),
                                        "views": args.views or model.cfg.test_time_views, "settings": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
