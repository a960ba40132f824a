"""Round-trip numbers for the issue-13 note: render -> export views_release -> import -> pack both."""
import sys, json, tempfile
from pathlib import Path
import numpy as np, pyarrow as pa
from pipeline.meshsets import build_index, INDEX_SCHEMA
from pipeline.params import MeshesConfig, PackConfig, SplitConfig
from pipeline.splits import make_split, write_split
from pipeline.pack import pack
from pipeline.views import render_index, read_views, decode_mask, decode_rgb
from pipeline.views_release import export_views_release, index_rows
from render import RenderConfig
def main():
    base = Path(tempfile.mkdtemp())
    rows = build_index(MeshesConfig(objects_per_category=2), base / "m").to_pylist()
    render_index(rows, RenderConfig(), base / "views", progress=False)
    export_views_release(base / "views", base / "vr", base / "lvis.json")
    irows = index_rows(MeshesConfig(source=str(base / "vr"), lvis_annotations=str(base / "lvis.json"), objects_per_category=1000))
    render_index(irows, RenderConfig(backend="views_release"), base / "imp", progress=False)
    a, b = read_views(base / "views").to_pylist(), read_views(base / "imp").to_pylist()
    dR = max(np.abs(np.subtract(x["R"], y["R"])).max() for x, y in zip(a, b))
    masks = sum((decode_mask(x["mask_png"]) == decode_mask(y["mask_png"])).all() for x, y in zip(a, b))
    rgb = sum((decode_rgb(x["rgb_png"]) == decode_rgb(y["rgb_png"])).all() for x, y in zip(a, b))
    cam = max(np.abs(np.subtract(x["cam_pos"], y["cam_pos"])).max() for x, y in zip(a, b))
    out = {"views": len(a), "objects": len(rows), "max_abs_R_diff": float(dR), "max_abs_cam_pos_diff": float(cam),
           "masks_identical": int(masks), "rgb_identical": int(rgb)}
    packs = {}
    for name, v, r in (("orig", base / "views", rows), ("imp", base / "imp", irows)):
        write_split(make_split(r, SplitConfig()), base / f"s{name}.json")
        packs[name] = pack(v, base / f"s{name}.json", PackConfig(train_pairs_per_object=48), base / f"p{name}")
    for split in ("train", "val", "test"):
        pa_, pb = packs["orig"][split], packs["imp"][split]
        def tab(n, s, k, split=split): return pa.ipc.open_file(pa.memory_map(str(base / f"p{n}" / split / s[k]["file"]))).read_all()
        worst, same_rgba, equal_cols = 0.0, True, True
        for sa, sb in zip(pa_["shards"], pb["shards"]):
            ta, tb = tab("orig", sa, "pairs"), tab("imp", sb, "pairs")
            worst = max(worst, float(np.abs(np.array(ta["dR"].to_pylist()) - np.array(tb["dR"].to_pylist())).max()))
            equal_cols &= all(ta[c].to_pylist() == tb[c].to_pylist() for c in ta.column_names if c not in ("dR", "angle_deg"))
            same_rgba &= tab("orig", sa, "views")["rgba"].to_pylist() == tab("imp", sb, "views")["rgba"].to_pylist()
        out[split] = {"pairs": pa_["counts"]["pairs"], "pairs_imported": pb["counts"]["pairs"], "max_abs_dR_diff": worst,
                      "other_pair_columns_equal": bool(equal_cols), "view_crops_byte_equal": bool(same_rgba)}
    print(json.dumps(out, indent=1))
    

if __name__ == "__main__":
    main()
