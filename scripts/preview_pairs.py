"""Sheet of packed pairs turned to their canonical pose, as a model with model.canonical_inplane sees them.

    python -m scripts.preview_pairs data/shards/test docs/pack_test_pairs_canonical.png [--image-size 96] [--pairs 5]

(`python -m pipeline.pairs.loader SPLIT_DIR` draws the pairs as packed.) Kept out of pipeline/ on
purpose: the train stage depends on pipeline/pairs/loader.py, and a preview tool should not retrain.
"""
import argparse
from pathlib import Path

import cv2
import numpy as np

from pipeline.pairs.loader import PairDataset, preview

if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--image-size", type=int, default=96)
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    dataset = PairDataset(args.split_dir, args.image_size, seed=args.seed, canonical=True)
    rng = np.random.default_rng(args.seed)
    indices = np.sort(rng.choice(len(dataset), size=min(args.pairs, len(dataset)), replace=False))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(preview(dataset, indices), cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}")
