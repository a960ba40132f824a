"""A run of the render stage: render what is not done yet, write the manifest, publish the views."""
from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any, Collection, Iterable, Sequence

from pipeline.files import sha256_file, write_atomic
from pipeline.rendering.tasks import ObjectTask
from pipeline.rendering.units import done_units, make_tasks, params_digest, select_part
from pipeline.rendering.views import FORMAT, REJECTS_DIR, reject_path, shard_metadata, shard_path
from render.config import RenderConfig
from pipeline.rendering.tasks import RunSummary

log = logging.getLogger(__name__)


# --- a run -------------------------------------------------------------------------------


# --- manifest ------------------------------------------------------------------------------

def write_manifest(out_dir: Path, tasks: Sequence[ObjectTask], config: RenderConfig) -> dict[str, Any]:
    """``manifest.json`` and ``rejects.json`` of what ``out_dir`` holds for ``tasks``."""
    shards, rejects = [], []
    for task in tasks:
        path = shard_path(out_dir, task.object_id)
        if path.is_file():
            metadata = shard_metadata(path) or {}
            if metadata.get("unit_key") == task.unit_key:
                shards.append({"path": path.name, "object_id": task.object_id, "category": task.category,
                               "rows": int(metadata.get("rows", 0)), "bytes": path.stat().st_size,
                               "sha256": sha256_file(path)})
                continue
        path = reject_path(out_dir, task.object_id)
        if path.is_file():
            record = json.loads(path.read_text())
            if record.get("unit_key") == task.unit_key:
                rejects.append({"object_id": task.object_id, "category": task.category, "reason": record["reason"]})
    missing = len(tasks) - len(shards) - len(rejects)
    manifest = {
        "format": FORMAT,
        "params_digest": params_digest(config),
        "backend": config.backend if config.backend != "blender" else f"blender-{config.blender.engine}",
        # imported views keep their files' size and count: each shard row says its own
        "image_size": config.image_size if config.backend != "views_release" else None,
        "views_per_object": config.views_per_object if config.backend != "views_release" else None,
        "objects": len(tasks), "rendered": len(shards), "rejected": len(rejects), "missing": missing,
        "complete": missing == 0,
        "rows": sum(s["rows"] for s in shards),
        "bytes": sum(s["bytes"] for s in shards),
        "rejects": "rejects.json",
        "shards": shards,
    }
    write_atomic(out_dir / "rejects.json", (json.dumps(rejects, indent=1) + "\n").encode())
    write_atomic(out_dir / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
    return manifest


# --- the stage -----------------------------------------------------------------------------

def render_index(rows: Iterable[dict[str, Any]], config: RenderConfig, out_dir: Path,
                 part: tuple[int, int] = (0, 1), workers: int | None = None,
                 progress: bool = True, only: Collection[str] | None = None) -> tuple[RunSummary, dict[str, Any]]:
    """Render the objects of ``part`` that are not done yet, then rewrite the manifest.

    ``only``: the object ids to render and list (the split's); None = every object of the index.
    Finished shards of the index's other objects stay in ``out_dir`` (a later split may want them).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / REJECTS_DIR).mkdir(exist_ok=True)
    every_task = make_tasks(rows, config)
    shards, rejects = done_units(out_dir, every_task)
    wanted = None if only is None else set(only)
    tasks = every_task if wanted is None else [t for t in every_task if t.object_id in wanted]
    mine = select_part(tasks, part)
    todo = [t for t in mine if t.object_id not in shards and t.object_id not in rejects]
    if workers is None:
        workers = config.workers or len(os.sched_getaffinity(0))
    from pipeline.rendering.executors import run_pool, run_ray  # they import this module

    if config.executor == "ray":
        log.info("render: %d objects in the index, %d in part %d/%d, %d already done, %d to render as Ray tasks "
                 "(%s)", len(every_task), len(mine), part[0], part[1], len(mine) - len(todo), len(todo), config.backend)
        summary = run_ray(todo, config, out_dir, local_cpus=workers, progress=progress)
    else:
        workers = max(1, min(workers, len(todo))) if todo else 0
        log.info("render: %d objects in the index, %d in part %d/%d, %d already done, %d to render with %d %s "
                 "worker(s)", len(every_task), len(mine), part[0], part[1], len(mine) - len(todo), len(todo), workers,
                 config.backend)
        summary = run_pool(todo, config, out_dir, workers, progress=progress)
    summary.skipped = len(mine) - len(todo)
    manifest = write_manifest(out_dir, tasks, config)
    return summary, manifest


def publish_views(work_dir: Path, out_dir: Path, manifest: dict[str, Any]) -> None:
    """Make ``out_dir`` exactly the views of ``manifest`` in ``work_dir``, as hard links.

    The work folder keeps every finished shard between runs (resume, and objects added to the
    index render alone); ``out_dir`` holds only the current set, so a DVC output without
    ``persist`` (which the run cache cannot restore) still resumes. Built beside ``out_dir``
    under a temporary name and renamed into place.
    """
    names = [s["path"] for s in manifest["shards"]] + ["manifest.json", "rejects.json"]
    names += [str(reject_path(Path(), r["object_id"])) for r in json.loads((work_dir / "rejects.json").read_text())]
    staging = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    if staging.exists():
        shutil.rmtree(staging)
    (staging / REJECTS_DIR).mkdir(parents=True)
    for name in names:
        os.link(work_dir / name, staging / name)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(staging, out_dir)


def summary_line(summary: RunSummary, backend: str) -> str:
    """The stage's final throughput line, and where the worker time went."""
    busy = sum(summary.timings.values())
    parts = ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in sorted(summary.timings.items(), key=lambda kv: -kv[1])
                      if busy > 0)
    return (f"render: {summary.rendered} objects ({summary.views} views) in {summary.seconds:.1f} s: "
            f"{summary.views_per_second:.1f} views/s with {summary.workers} {backend} "
            f"{'worker(s)' if summary.executor == 'pool' else 'Ray task slot(s)'} "
            f"(start-up {summary.startup:.1f} s); {summary.rejected} rejected, {summary.skipped} already done"
            + (f"; worker time: {parts}" if parts else ""))


