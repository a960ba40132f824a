"""Benchmark of the render stage: views/s per backend, per process and for the pool.

    python bench/render.py [--objects 48] [--out metrics/bench_render.json]
                           [--sheet metrics/render_contact_sheet.png]

Renders objects of the default procedural set (``data/meshes/index.parquet`` when it
exists, else the set is generated into a temporary folder), every k-th object so all
categories appear, with each backend in one run:

- ``per_process``: one renderer in one process (Blender: its child process, all threads),
  on up to 12 objects, warm (a first object, shader compilation and bpy start-up excluded), including PNG
  encoding and the shard write, with the time breakdown (load, build, draw, readback,
  post, encode, write) in ms per view;
- ``pool``: the stage's own ``render_index`` with one worker per core, wall clock from
  start to manifest (``views_per_s``) and without worker start-up (``steady_views_per_s``);
- bytes per view (RGB + mask PNGs and the Arrow framing).

The baseline, measured in the same run, is pyrender as it comes (4x MSAA framebuffer,
``antialias: true``); ratios compare every case with it. Also writes a contact sheet of the
pyrender pool's views and masks.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipeline.meshsets import build_index, load_normalized_mesh, read_index  # noqa: E402
from pipeline.params import MeshesConfig  # noqa: E402
from pipeline.views import (contact_sheet_from_views, make_tasks, render_index, render_object,  # noqa: E402
                            select_part, write_atomic)
from render import BlenderConfig, RenderConfig, make_renderer  # noqa: E402

TARGETS = {"pyrender": 60.0, "blender-workbench": 10.0}  # pool views/s on the 2-core box at 256 px


def cases(objects: int) -> list[tuple[str, RenderConfig, int, int]]:
    """(name, config, objects for the pool, objects for one process incl. one warm-up)."""
    base = RenderConfig()
    cycles = BlenderConfig(engine="cycles", samples=16)
    return [
        ("pyrender-msaa-baseline", dataclasses.replace(base, antialias=True), objects, 13),
        ("pyrender", base, objects, 13),
        ("blender-workbench", dataclasses.replace(base, backend="blender"), max(4, objects // 3), 7),
        ("blender-cycles-16spp", dataclasses.replace(base, backend="blender", blender=cycles),
         max(2, objects // 12), 2),
    ]


def index_rows(scratch: Path) -> list[dict]:
    index = ROOT / "data" / "meshes" / "index.parquet"
    if index.is_file():
        return read_index(index, only_ok=False)
    table = build_index(MeshesConfig(), scratch / "meshes")
    return table.to_pylist()


def per_process(config: RenderConfig, tasks, scratch: Path) -> dict:
    out = scratch / "per_process"
    out.mkdir(parents=True, exist_ok=True)
    totals, views, failed = defaultdict(float), 0, 0
    with make_renderer(config) as renderer:
        render_object(renderer, tasks[0], config, out, load_normalized_mesh)  # warm-up, not counted
        start = time.perf_counter()
        for task in tasks[1:]:
            result = render_object(renderer, task, config, out, load_normalized_mesh)
            views += result.views
            failed += result.status != "ok"
            for key, value in result.timings.items():
                totals[key] += value
        seconds = time.perf_counter() - start
    return {"views": views, "seconds": round(seconds, 3), "views_per_s": round(views / seconds, 2),
            "rejected": failed,
            "ms_per_view": {k: round(1000 * v / max(views, 1), 3) for k, v in sorted(totals.items())}}


def pool(config: RenderConfig, rows, workers: int, out: Path) -> dict:
    summary, manifest = render_index(rows, config, out, workers=workers, progress=False)
    steady = summary.seconds - summary.startup
    return {"workers": summary.workers, "views": summary.views, "seconds": round(summary.seconds, 3),
            "startup_s": round(summary.startup, 3), "views_per_s": round(summary.views_per_second, 2),
            "steady_views_per_s": round(summary.views / steady, 2) if steady > 0 else None,
            "rejected": summary.rejected,
            "bytes_per_view": round(manifest["bytes"] / max(manifest["rows"], 1), 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=48, help="pool objects for pyrender (fewer for Blender)")
    parser.add_argument("--out", type=Path, default=ROOT / "metrics" / "bench_render.json")
    parser.add_argument("--sheet", type=Path, default=ROOT / "metrics" / "render_contact_sheet.png")
    args = parser.parse_args(argv)
    workers = len(os.sched_getaffinity(0))
    results: dict = {"image_size": RenderConfig().image_size, "views_per_object": RenderConfig().views_per_object,
                     "cpu_cores": workers, "load_average_at_start": list(os.getloadavg()), "cases": {}}
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        scratch = Path(tmp)
        rows = index_rows(scratch)
        for name, config, count, single in cases(args.objects):
            tasks = make_tasks(rows, config)
            chosen = select_part(tasks, (0, max(1, len(tasks) // count)))[:count]
            ids = {t.object_id for t in chosen}
            subset = [r for r in rows if r["object_id"] in ids]
            print(f"== {name}: {len(chosen)} objects", flush=True)
            case = {"objects": len(chosen),
                    "per_process": per_process(config, chosen[:single], scratch / name),
                    "pool": pool(config, subset, workers, scratch / name / "pool")}
            results["cases"][name] = case
            print(f"   per process {case['per_process']['views_per_s']} views/s "
                  f"{case['per_process']['ms_per_view']}; pool {case['pool']['views_per_s']} views/s "
                  f"(steady {case['pool']['steady_views_per_s']}), {case['pool']['bytes_per_view']} B/view",
                  flush=True)
            if name == "pyrender":
                print(f"   contact sheet: {contact_sheet_from_views(scratch / name / 'pool', args.sheet)}")
    baseline = results["cases"]["pyrender-msaa-baseline"]
    results["baseline"] = "pyrender-msaa-baseline"
    for name, case in results["cases"].items():
        case["ratio_to_baseline"] = {
            "per_process": round(case["per_process"]["views_per_s"] / baseline["per_process"]["views_per_s"], 3),
            "pool": round(case["pool"]["views_per_s"] / baseline["pool"]["views_per_s"], 3)}
    results["targets"] = {name: {"pool_views_per_s": target,
                                 "measured": results["cases"][name]["pool"]["views_per_s"],
                                 "steady": results["cases"][name]["pool"]["steady_views_per_s"],
                                 "met": results["cases"][name]["pool"]["views_per_s"] >= target}
                          for name, target in TARGETS.items()}
    results["load_average_at_end"] = list(os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, (json.dumps(results, indent=1) + "\n").encode())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
