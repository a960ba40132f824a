"""Pack throughput: the pack stage's split packing against the same code with two formulas as they
were before (kept here), on the same views; the outputs must be the same bytes.

What changed (tests pin both to the old results):
  - ``encode_view``'s box: non-black pixels as the OR of the three uint8 planes, not ``bgr.max(axis=2) > 0``;
  - ``table_from_columns``: each binary column (the view crops, the depth) laid out from one join of its
    values instead of Arrow's builder.

    python -m bench.pack [--views data/views] [--objects 120] [--rounds 3] [--out metrics/bench_pack.json]

``--views`` is a render output (the default run's ``data/views``); without one, synthetic 256 px views
(tests/synthetic_views.py, with depth) stand in. The variants alternate over ``--rounds`` in one
process, so load from other processes hits them alike; the before variant is the ratio's baseline.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

import pipeline.pairs.packing as pack
import pipeline.pairs.shards as shards
from pipeline.params import load_params

BASELINE = "before"


def encode_view_before(rgb_png: bytes, mask_png: bytes, codec: str = "lz4"):
    """encode_view as it was: the box from ``bgr.max(axis=2) > 0``."""
    bgr = shards.decode_png(rgb_png, cv2.IMREAD_COLOR)
    mask = shards.decode_png(mask_png, cv2.IMREAD_GRAYSCALE) > 0
    alpha = mask.astype(np.uint8) * 255
    x, y, w, h = cv2.boundingRect(((bgr.max(axis=2) > 0) | mask).astype(np.uint8))
    if w == 0 or h == 0:
        x, y, w, h = 0, 0, 1, 1
    rgba = np.dstack([cv2.cvtColor(bgr[y:y + h, x:x + w], cv2.COLOR_BGR2RGB), alpha[y:y + h, x:x + w]])
    outline = shards.mask_outline(alpha[y:y + h, x:x + w], (x, y))
    return shards.encode_rgba(rgba, codec), x, y, int(mask.sum()), outline.round().astype(np.int64).reshape(-1).tolist()


@contextlib.contextmanager
def formulas(variant: str):
    """Swap the pack module's two functions for the old ones while ``variant`` is "before"."""
    saved = pack.encode_view, pack.table_from_columns
    if variant == BASELINE:
        pack.encode_view = encode_view_before
        pack.table_from_columns = lambda columns, schema: pa.table(columns, schema=schema)
    try:
        yield
    finally:
        pack.encode_view, pack.table_from_columns = saved


def pack_once(source, objects: dict[str, str], params, variant: str) -> tuple[float, dict[str, str]]:
    with tempfile.TemporaryDirectory() as tmp, formulas(variant):
        start = time.perf_counter()
        pack.pack_split("val", objects, source, params.pack, Path(tmp) / "val", [], "bench")
        seconds = time.perf_counter() - start
        digests = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((Path(tmp) / "val").iterdir())}
    return seconds, digests


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=Path, default=Path("data/views"))
    ap.add_argument("--objects", type=int, default=120)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="metrics/bench_pack.json")
    args = ap.parse_args()
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    with tempfile.TemporaryDirectory() as scratch:
        views = args.views
        if not (views / "manifest.json").is_file():
            from tests.synthetic_views import write_views
            views = write_views(Path(scratch) / "views", {f"obj_{i:04d}": "thing" for i in range(args.objects)},
                                n_views=params.render.views_per_object, size=256, depth=True)
        source = pack.ViewSource.open(views)
        objects = {o: source.get(o)[0]["category"] for o in sorted(source.rows)[:args.objects]}
        n_views = sum(len(source.rows[o]) for o in objects)
        times: dict[str, list[float]] = {BASELINE: [], "after": []}
        outputs = {}
        for _ in range(args.rounds):
            for variant in times:
                seconds, outputs[variant] = pack_once(source, objects, params, variant)
                times[variant].append(seconds)
    if outputs[BASELINE] != outputs["after"]:
        raise SystemExit("bench/pack.py: the two variants wrote different shards")
    median = {k: statistics.median(v) for k, v in times.items()}
    result = {"views": str(views if views == args.views else "synthetic"), "objects": len(objects), "views_packed": n_views,
              "rounds": args.rounds, "cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0],
              "seconds": times, "median_s": median, "ms_per_view": {k: 1e3 * v / n_views for k, v in median.items()},
              "ratio_after_to_before": median["after"] / median[BASELINE], "same_bytes": True}
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
