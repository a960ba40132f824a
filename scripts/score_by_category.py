"""Score models on a split per category group: the pairs of each category, and of all but one family.

    python scripts/score_by_category.py MODEL [MODEL ...] --split data/shards/val [--exclude assembly] [--out J]

Validation holds two kinds of objects: a few of each seen category (with
split.train_objects_per_category 1, categories the model saw one object of) and the held-out
assemblies. A change that helps the unseen test categories should help the first group too; one
that helps the test categories alone fits their shapes, not what transfers. Each model answers with
its own ``model.test_time_views``, as evaluate scores it.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.ipc as ipc
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402
from sacpose.training import rotation_errors  # noqa: E402


def pair_categories(split_dir: Path) -> dict[int, str]:
    """pair_id -> category, from the split's pair shards."""
    categories: dict[int, str] = {}
    for path in sorted(split_dir.glob("*.pairs.arrow")):
        table = ipc.open_file(path).read_all().select(["pair_id", "category"]).to_pydict()
        categories.update(zip(table["pair_id"], table["category"]))
    if not categories:
        raise SystemExit(f"{split_dir}: no *.pairs.arrow shards")
    return categories


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", type=Path, nargs="+")
    parser.add_argument("--split", type=Path, required=True)
    parser.add_argument("--exclude", default="assembly", help="the family scored apart from the categories")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    categories = pair_categories(args.split)
    report = {}
    for path in args.models:
        model = load_model(path)[0]
        loader = make_loader(args.split, model.cfg.image_size, 64, canonical=model.cfg.canonical_inplane)
        result = rotation_errors(model, loader, torch.device("cpu"))
        names = np.array([categories[int(p)] for p in result["pair_id"]])
        groups = {"categories": names != args.exclude, args.exclude: names == args.exclude,
                  **{name: names == name for name in sorted(set(names))}}
        report[str(path)] = {g: summarise_errors(result["error_deg"][m]) for g, m in groups.items() if m.any()}
        row = report[str(path)]
        print(f"{path}: categories mAE {row['categories']['mae_deg']:.2f} Acc@15 {row['categories']['acc15']:.3f} "
              f"Acc@30 {row['categories']['acc30']:.3f} ({row['categories']['pairs']} pairs); {args.exclude} "
              f"{row.get(args.exclude, {}).get('mae_deg', float('nan')):.2f}", flush=True)
    if args.out:
        args.out.write_text(json.dumps({"split": str(args.split), "models": report}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
