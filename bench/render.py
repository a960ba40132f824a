"""Benchmark of the render stage: views/s per backend, per process and for the pool.

    python -m bench.render [--objects 48] [--out metrics/bench_render.json]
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

``ray_vs_pool``: the pyrender case's objects rendered by ``render.executor: ray`` on a local
Ray cluster of one CPU per core, against the pool on the same objects in the same process
(pool, Ray with fresh workers, Ray with warm workers, pool again; the pool's number is the
mean of its two runs). Ray's ``views_per_s`` counts from the first task submitted, its
workers' start-up included as the pool's is; the cluster's own start is reported apart
(``cluster_start_s``, once per cluster's life). Ray binds to the machine's interfaces, so
this part runs in a loopback-only network namespace (``unshare -n``, root); elsewhere it is
skipped with the reason. ``--ray-only`` measures just this.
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
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from pipeline.meshsets.index import read_index
from pipeline.meshsets.sources import build_index
from pipeline.meshsets.loading import load_normalized_mesh
from pipeline.params import MeshesConfig
from pipeline.files import write_atomic
from pipeline.rendering.run import render_index
from pipeline.rendering.units import make_tasks, render_object, select_part
from pipeline.rendering.views import contact_sheet_from_views
from render import BlenderConfig, RenderConfig, make_renderer

TARGETS = {"pyrender": 60.0, "blender-workbench": 10.0}  # pool views/s on the 2-core box at 256 px


def cases(objects: int, smoke: bool = False) -> list[tuple[str, RenderConfig, int, int]]:
    """(name, config, objects for the pool, objects for one process incl. one warm-up)."""
    base = RenderConfig()
    cycles = BlenderConfig(engine="cycles", samples=16)
    if smoke:  # pyrender against its baseline on a few objects: the code paths, not the numbers
        return [("pyrender-msaa-baseline", dataclasses.replace(base, antialias=True), objects, 2),
                ("pyrender", base, objects, 2)]
    return [
        ("pyrender-msaa-baseline", dataclasses.replace(base, antialias=True), objects, 13),
        ("pyrender", base, objects, 13),
        ("blender-workbench", dataclasses.replace(base, backend="blender"), max(4, objects // 3), 7),
        ("blender-cycles-16spp", dataclasses.replace(base, backend="blender", blender=cycles),
         max(2, objects // 12), 2),
    ]


def index_rows(scratch: Path, smoke: bool = False) -> list[dict]:
    index = ROOT / "data" / "meshes" / "index.parquet"
    if index.is_file() and not smoke:
        return read_index(index, only_ok=False)
    config = MeshesConfig(categories=("mug", "chair"), objects_per_category=2, workers=1) if smoke else MeshesConfig()
    table = build_index(config, scratch / "meshes")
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


def ray_child(spec_path: str, out_path: str) -> int:
    """Inside the namespace: pool and Ray on the same objects, alternating; JSON to ``out_path``."""
    import ray

    spec = json.loads(Path(spec_path).read_text())
    rows, workers, scratch = spec["rows"], spec["workers"], Path(spec["scratch"])
    config = RenderConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in spec["config"].items()})
    ray_config = dataclasses.replace(config, executor="ray")
    runs = {"pool_first": pool(config, rows, workers, scratch / "pool_first")}
    start = time.perf_counter()
    ray.init(num_cpus=workers, include_dashboard=False)
    cluster_start = time.perf_counter() - start
    try:
        runs["ray_fresh_workers"] = pool(ray_config, rows, workers, scratch / "ray_fresh")
        runs["ray_warm_workers"] = pool(ray_config, rows, workers, scratch / "ray_warm")
    finally:
        ray.shutdown()
    runs["pool_second"] = pool(config, rows, workers, scratch / "pool_second")
    same = {name: sorted(p.name for p in (scratch / name).glob("views-*.arrow")) for name in
            ("pool_first", "ray_fresh", "ray_warm", "pool_second")}
    from pipeline.files import sha256_file
    digests = {name: [sha256_file(scratch / name / f) for f in files] for name, files in same.items()}
    pool_rate = (runs["pool_first"]["views_per_s"] + runs["pool_second"]["views_per_s"]) / 2
    views = runs["ray_fresh_workers"]["views"]
    with_start = views / (runs["ray_fresh_workers"]["seconds"] + cluster_start)
    result = {"objects": len({r["object_id"] for r in rows}), "cpus": workers, "cluster_start_s": round(cluster_start, 3),
              "runs": runs, "pool_views_per_s": round(pool_rate, 2),
              "ratio_ray_to_pool": round(runs["ray_fresh_workers"]["views_per_s"] / pool_rate, 3),
              "ratio_ray_warm_workers_to_pool": round(runs["ray_warm_workers"]["views_per_s"] / pool_rate, 3),
              "ratio_ray_with_cluster_start_to_pool": round(with_start / pool_rate, 3),
              "target_ratio": 0.9, "shards_identical": len(set(map(tuple, digests.values()))) == 1}
    result["met"] = result["ratio_ray_to_pool"] >= result["target_ratio"]
    Path(out_path).write_text(json.dumps(result, indent=1))
    return 0


def ray_against_pool(config: RenderConfig, rows, workers: int, scratch: Path) -> dict:
    """Run :func:`ray_child` in a loopback-only network namespace; its JSON, or why it was skipped."""
    import subprocess

    from pipeline.config import to_mapping
    from tests.netns import environment, loopback_only_problem, wrap

    try:
        import ray  # noqa: F401
    except ImportError:
        return {"skipped": "ray is not installed (pip install -c constraints.txt -e '.[ray]')"}
    problem = loopback_only_problem()
    if problem:
        return {"skipped": problem}
    scratch.mkdir(parents=True, exist_ok=True)
    spec = {"rows": rows, "workers": workers, "scratch": str(scratch), "config": to_mapping(config)}
    spec["config"].pop("blender")  # pyrender only
    (scratch / "spec.json").write_text(json.dumps(spec, default=str))
    out = scratch / "ray.json"
    done = subprocess.run(wrap([sys.executable, str(Path(__file__).resolve()), "--ray-child", str(scratch / "spec.json"),
                                str(out)]), env=environment(), capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ray benchmark failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}")
    return json.loads(out.read_text())


def print_ray(result: dict) -> None:
    if "skipped" in result:
        print(f"   ray vs pool: skipped ({result['skipped']})")
        return
    runs = result["runs"]
    print(f"   ray vs pool on {result['objects']} objects, {result['cpus']} CPUs: pool {result['pool_views_per_s']} "
          f"views/s, ray {runs['ray_fresh_workers']['views_per_s']} (warm workers "
          f"{runs['ray_warm_workers']['views_per_s']}); ratio {result['ratio_ray_to_pool']} "
          f"(target >= {result['target_ratio']}), cluster start {result['cluster_start_s']} s, "
          f"shards identical: {result['shards_identical']}", flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--objects", type=int, default=48, help="pool objects for pyrender (fewer for Blender)")
    parser.add_argument("--out", type=Path, default=ROOT / "metrics" / "bench_render.json")
    parser.add_argument("--sheet", type=Path, default=ROOT / "metrics" / "render_contact_sheet.png")
    parser.add_argument("--ray-only", action="store_true", help="only the ray_vs_pool comparison")
    parser.add_argument("--ray-child", nargs=2, metavar=("SPEC", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("--smoke", action="store_true", help="pyrender and its baseline on a few generated objects, no Ray (tests)")
    args = parser.parse_args(argv)
    if args.ray_child:
        return ray_child(*args.ray_child)
    workers = len(os.sched_getaffinity(0))
    results: dict = {"image_size": RenderConfig().image_size, "views_per_object": RenderConfig().views_per_object,
                     "cpu_cores": workers, "load_average_at_start": list(os.getloadavg()), "cases": {}}
    with tempfile.TemporaryDirectory(prefix="bench-render-") as tmp:
        scratch = Path(tmp)
        rows = index_rows(scratch, args.smoke)
        for name, config, count, single in cases(args.objects, args.smoke):
            tasks = make_tasks(rows, config)
            chosen = select_part(tasks, (0, max(1, len(tasks) // count)))[:count]
            ids = {t.object_id for t in chosen}
            subset = [r for r in rows if r["object_id"] in ids]
            if name == "pyrender" and not args.smoke:
                results["ray_vs_pool"] = ray_against_pool(config, subset, workers, scratch / "ray")
                print_ray(results["ray_vs_pool"])
            if args.ray_only:
                continue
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
    if args.ray_only:
        results["load_average_at_end"] = list(os.getloadavg())
        args.out.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(args.out, (json.dumps(results, indent=1) + "\n").encode())
        print(f"wrote {args.out}")
        return 0
    baseline = results["cases"]["pyrender-msaa-baseline"]
    results["baseline"] = "pyrender-msaa-baseline"
    for name, case in results["cases"].items():
        case["ratio_to_baseline"] = {
            "per_process": round(case["per_process"]["views_per_s"] / baseline["per_process"]["views_per_s"], 3),
            "pool": round(case["pool"]["views_per_s"] / baseline["pool"]["views_per_s"], 3)}
    results["targets"] = {} if args.smoke else {name: {"pool_views_per_s": target,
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
