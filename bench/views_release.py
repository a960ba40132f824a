"""Benchmark of the views_release import: views/s beside pyrender's render rate, same machine, same run.

    python -m bench.views_release [--objects 24] [--sizes 512 256] [--out metrics/bench_views_release.json]

For each image size (512 px is Zero123's): the render stage's pool renders ``--objects``
procedural objects with pyrender (the baseline, ``render.antialias: false`` as in
params.yaml), the result is exported in Zero123's layout (``NNN.png`` RGBA + ``NNN.npy``),
then the same pool imports it with ``render.backend: views_release``. Both use one
worker per core and count wall clock from start to manifest (``views_per_s``) and without
worker start-up (``steady_views_per_s``). The import reads files that were just written,
so from the page cache: a cold 1.5 TB download is bounded by the disk instead, hence the
source MB/s in the output. ``ratio`` is import / render.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipeline.files import write_atomic
from pipeline.meshsets.sources import build_index
from pipeline.params import MeshesConfig, ShapeFamilies
from pipeline.rendering.run import render_index
from pipeline.formats.views_release import export_views_release, index_rows
from render import RenderConfig


def run(rows, config: RenderConfig, workers: int, out: Path) -> dict:
    summary, manifest = render_index(rows, config, out, workers=workers, progress=False)
    steady = summary.seconds - summary.startup
    return {"workers": summary.workers, "objects": summary.rendered, "views": summary.views,
            "rejected": summary.rejected, "seconds": round(summary.seconds, 3),
            "startup_s": round(summary.startup, 3), "views_per_s": round(summary.views_per_second, 2),
            "steady_views_per_s": round(summary.views / steady, 2) if steady > 0 else None}


def folder_megabytes(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 2**20


def bench_size(size: int, mesh_rows, workers: int, scratch: Path) -> dict:
    render_config = dataclasses.replace(RenderConfig(), image_size=size)
    rendered = scratch / f"render-{size}"
    print(f"== {size} px: pyrender, {len(mesh_rows)} objects", flush=True)
    render = run(mesh_rows, render_config, workers, rendered)
    root, lvis = scratch / f"views_release-{size}", scratch / f"lvis-{size}.json"
    export_views_release(rendered, root, lvis)
    rows = index_rows(MeshesConfig(source=str(root), lvis_annotations=str(lvis), objects_per_category=100_000))
    print(f"== {size} px: views_release import, {len(rows)} objects", flush=True)
    imported = run(rows, RenderConfig(backend="views_release"), workers, scratch / f"import-{size}")
    source_mb = folder_megabytes(root)
    imported["source_mb"] = round(source_mb, 2)
    imported["source_mb_per_s"] = round(source_mb / imported["seconds"], 2)
    ratio = {"wall": round(imported["views_per_s"] / render["views_per_s"], 3)}
    if imported["steady_views_per_s"] and render["steady_views_per_s"]:
        ratio["steady"] = round(imported["steady_views_per_s"] / render["steady_views_per_s"], 3)
    print(f"   pyrender {render['views_per_s']} views/s (steady {render['steady_views_per_s']}); import "
          f"{imported['views_per_s']} views/s (steady {imported['steady_views_per_s']}, "
          f"{imported['source_mb_per_s']} MB/s); import / render {ratio}", flush=True)
    return {"pyrender_baseline": render, "views_release_import": imported, "ratio_import_to_render": ratio}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=24, help="procedural objects (2 per category at 24)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 256], help="image sides, px")
    parser.add_argument("--out", type=Path, default=ROOT / "metrics" / "bench_views_release.json")
    args = parser.parse_args(argv)
    workers = len(os.sched_getaffinity(0))
    per_category = max(1, -(-args.objects // 12))
    results: dict = {"objects": args.objects, "views_per_object": RenderConfig().views_per_object,
                     "cpu_cores": workers, "load_average_at_start": list(os.getloadavg()),
                     "baseline": "pyrender render pool at the same size", "sizes": {}}
    with tempfile.TemporaryDirectory(prefix="bench-views-release-") as tmp:
        scratch = Path(tmp)
        # the twelve categories alone: their objects, not the training assemblies and families
        mesh_rows = build_index(MeshesConfig(objects_per_category=per_category, assemblies=0,
                                             shape_families=ShapeFamilies()),
                                scratch / "meshes").to_pylist()
        mesh_rows = sorted(mesh_rows, key=lambda r: r["object_id"])[:: max(1, len(mesh_rows) // args.objects)]
        mesh_rows = mesh_rows[:args.objects]
        for size in args.sizes:
            results["sizes"][str(size)] = bench_size(size, mesh_rows, workers, scratch)
    results["load_average_at_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, json.dumps(results, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
