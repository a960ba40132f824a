"""Round trip of the views_release import on the embedded set, with numbers.

    python scripts/views_release_roundtrip.py [--objects-per-category 2]

Renders procedural objects (params defaults: 256 px, 12 views), exports them in Zero123's
layout (``NNN.png`` RGBA, ``NNN.npy`` world to Blender camera), imports them back with
``render.backend: views_release``, packs both and prints as JSON the largest R, cam_pos
and dR differences, how many masks and RGB images are identical, and whether the packed
pairs and view crops are equal. ``tests/test_views_release.py`` checks the same on a
smaller set.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.meshsets.sources import build_index  # noqa: E402
from pipeline.pairs.packing import pack  # noqa: E402
from pipeline.params import MeshesConfig, PackConfig, SplitConfig  # noqa: E402
from pipeline.meshsets.splits import make_split, write_split  # noqa: E402
from pipeline.rendering.run import render_index  # noqa: E402
from pipeline.rendering.views import decode_mask, decode_rgb, read_views  # noqa: E402
from pipeline.formats.views_release import export_views_release, index_rows  # noqa: E402
from render import RenderConfig  # noqa: E402


def compare_views(original: Path, imported: Path) -> dict:
    a, b = read_views(original).to_pylist(), read_views(imported).to_pylist()
    assert [(x["object_id"], x["view"]) for x in a] == [(y["object_id"], y["view"]) for y in b]
    return {
        "views": len(a),
        "max_abs_R_diff": max(float(np.abs(np.subtract(x["R"], y["R"])).max()) for x, y in zip(a, b)),
        "max_abs_cam_pos_diff": max(float(np.abs(np.subtract(x["cam_pos"], y["cam_pos"])).max())
                                    for x, y in zip(a, b)),
        "masks_identical": sum(bool((decode_mask(x["mask_png"]) == decode_mask(y["mask_png"])).all())
                               for x, y in zip(a, b)),
        "rgb_identical": sum(bool((decode_rgb(x["rgb_png"]) == decode_rgb(y["rgb_png"])).all()) for x, y in zip(a, b)),
    }


def _table(path: Path) -> pa.Table:
    with pa.memory_map(str(path), "r") as source:
        return pa.ipc.open_file(source).read_all()


def compare_packs(a_dir: Path, a: dict, b_dir: Path, b: dict) -> dict:
    worst, pairs_equal, crops_equal = 0.0, a["counts"]["pairs"] == b["counts"]["pairs"], True
    for sa, sb in zip(a["shards"], b["shards"]):
        pa_, pb = _table(a_dir / sa["pairs"]["file"]), _table(b_dir / sb["pairs"]["file"])
        worst = max(worst, float(np.abs(np.array(pa_["dR"].to_pylist()) - np.array(pb["dR"].to_pylist())).max()))
        pairs_equal &= all(pa_[c].to_pylist() == pb[c].to_pylist() for c in pa_.column_names
                           if c not in ("dR", "angle_deg"))
        crops_equal &= (_table(a_dir / sa["views"]["file"])["rgba"].to_pylist()
                        == _table(b_dir / sb["views"]["file"])["rgba"].to_pylist())
    return {"pairs": a["counts"]["pairs"], "pairs_imported": b["counts"]["pairs"], "max_abs_dR_diff": worst,
            "other_pair_columns_equal": bool(pairs_equal), "view_crops_byte_equal": bool(crops_equal)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects-per-category", type=int, default=2)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="views-release-roundtrip-") as tmp:
        base = Path(tmp)
        mesh_rows = build_index(MeshesConfig(objects_per_category=args.objects_per_category), base / "meshes").to_pylist()
        render_index(mesh_rows, RenderConfig(), base / "views", progress=False)
        export_views_release(base / "views", base / "views_release", base / "lvis.json")
        rows = index_rows(MeshesConfig(source=str(base / "views_release"), lvis_annotations=str(base / "lvis.json"),
                                       objects_per_category=100_000))
        render_index(rows, RenderConfig(backend="views_release"), base / "imported", progress=False)
        result = {"objects": len(rows), **compare_views(base / "views", base / "imported")}
        packed = {}
        for name, views, index in (("original", base / "views", mesh_rows), ("imported", base / "imported", rows)):
            write_split(make_split(index, SplitConfig()), base / f"split-{name}.json")
            packed[name] = pack(views, base / f"split-{name}.json", PackConfig(train_pairs_per_object=48),
                                base / f"shards-{name}")
        for split in ("train", "val", "test"):
            result[split] = compare_packs(base / "shards-original" / split, packed["original"][split],
                                          base / "shards-imported" / split, packed["imported"][split])
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
