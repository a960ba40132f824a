"""The render stage's work units: which objects to render (tasks, unit keys, ``--part``), one
object rendered into its view shard or a reject, and which units a folder already holds.

Every random draw of an object comes from ``default_rng([render.seed, stable_int(object_id)])``,
so its views do not change when other objects are added, removed or split across parts.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import time
import traceback
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from pipeline.files import write_atomic
from pipeline.rendering.views import REJECTS_DIR, SHARD_GLOB, encode_views, reject_path, shard_bytes, shard_metadata, shard_path
from render.camera import sample_cameras
from render.config import RenderConfig
from render.lighting import sample_lighting
from pipeline.rendering.tasks import ObjectResult, ObjectTask
from pipeline.seeds import object_rng

log = logging.getLogger(__name__)


# --- tasks ---------------------------------------------------------------------------------


# Settings that say where and how fast objects render, not what their pixels are: a change
# keeps every finished shard (the unit key ignores them).
EXECUTION_KEYS = ("workers", "executor", "ray_address", "ray_cpus_per_task", "ray_gpus_per_task", "ray_max_retries")


def params_digest(config: RenderConfig) -> str:
    """Digest of the settings that change pixels (not the executor's, nor ``blender.threads``;
    the blender section only when the backend is blender, its ``device`` only for Cycles)."""
    from pipeline.config import to_mapping  # not at import: workers need not load the params stack
    from pipeline.params import section_digest

    if config.backend == "views_release":  # only these change an imported view
        return section_digest({"backend": config.backend, "hfov_deg": config.hfov_deg,
                               "png_compression": config.png_compression})
    mapping = to_mapping(config)
    for key in EXECUTION_KEYS:
        mapping.pop(key, None)
    mapping["workers"] = 0  # the key the digest had before the executor settings existed
    if config.backend == "blender":
        mapping["blender"]["threads"] = 0
        if config.blender.engine != "cycles":
            mapping["blender"].pop("device")
    else:
        mapping["blender"] = to_mapping(type(config.blender)())
        mapping["blender"].pop("device")
    return section_digest(mapping)


def make_tasks(rows: Iterable[dict[str, Any]], config: RenderConfig) -> list[ObjectTask]:
    """Tasks of the index rows with status ok, sorted by object id."""
    digest = params_digest(config)
    tasks = []
    for row in rows:
        if row.get("status", "ok") != "ok":
            continue
        transform = tuple(float(v) for v in (row.get("transform") or np.eye(4).reshape(-1)))
        key = hashlib.sha256(json.dumps([digest, row["object_id"], row.get("sha256", ""), transform]).encode())
        tasks.append(ObjectTask(row["object_id"], row["category"], row["mesh_path"], transform,
                                row.get("sha256", ""), key.hexdigest()))
    tasks.sort(key=lambda t: t.object_id)
    ids = [t.object_id for t in tasks]
    if len(set(ids)) != len(ids):
        raise ValueError("mesh index has duplicate object_id values")
    return tasks


def parse_part(text: str) -> tuple[int, int]:
    """``"I/N"`` -> (I, N) with 0 <= I < N."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
    if not match or not 0 <= int(match.group(1)) < int(match.group(2)):
        raise ValueError(f"--part: {text!r} is not I/N with 0 <= I < N (e.g. 0/4)")
    return int(match.group(1)), int(match.group(2))


def select_part(tasks: Sequence[ObjectTask], part: tuple[int, int]) -> list[ObjectTask]:
    """Every N-th task from the I-th, in object-id order (parts partition the tasks)."""
    index, count = part
    return list(tasks[index::count])


# --- one object ----------------------------------------------------------------------------


def object_setup(config: RenderConfig, object_id: str):
    """The cameras and lighting of one object: independent child streams of its generator."""
    # spawn(3)'s first two children are spawn(2)'s: cameras and key light stay as they were
    camera_rng, light_rng, look_rng = object_rng(config.seed, object_id).spawn(3)
    cameras = sample_cameras(camera_rng, config.views_per_object, config.image_size, config.hfov_deg,
                             config.radius_range, config.elevation_range_deg, config.roll_range_deg)
    lighting = sample_lighting(light_rng, config.light_intensity_range, config.light_elevation_range_deg,
                               config.ambient_range, config.fill_lights, config.gloss_p, look_rng)
    return cameras, lighting


def render_shard(renderer, task: ObjectTask, config: RenderConfig, load_mesh) -> tuple[ObjectResult, bytes | None]:
    """Render and encode one object: (result, shard bytes), or a rejected result and None.

    Writes nothing, so an executor decides who writes (the pool's workers write their own;
    the Ray driver writes what its tasks return). A failure is a reject, not an exception.
    """
    timings: dict[str, float] = {}
    try:
        start = time.perf_counter()
        mesh = load_mesh(task.mesh_path, task.transform)  # a mesh, or a list of parts with their own materials
        faces = sum(len(part.faces) for part in (mesh if isinstance(mesh, list) else [mesh]))
        if faces > config.max_faces:
            raise _Reject(f"{faces} faces exceed render.max_faces={config.max_faces}")
        timings["load"] = time.perf_counter() - start
        cameras, lighting = object_setup(config, task.object_id)
        before = dict(renderer.timings)
        views = renderer.render(mesh, cameras, lighting)
        for key, value in renderer.timings.items():
            timings[key] = value - before.get(key, 0.0)
        if not any(view.mask.any() for view in views):
            raise _Reject(f"empty mask in all {len(views)} views")
        start = time.perf_counter()
        table = encode_views(task, cameras, views, config)
        data = shard_bytes(table, task)
        timings["encode"] = time.perf_counter() - start
        return ObjectResult(task.object_id, "ok", views=table.num_rows, bytes=len(data), timings=timings), data
    except _Reject as err:
        reason = str(err)
    except Exception as err:  # noqa: BLE001 - a broken mesh is this object's problem only
        reason = _describe(err)
        log.debug("object %s failed:\n%s", task.object_id, traceback.format_exc())
    return ObjectResult(task.object_id, "rejected", reason=reason, timings=timings), None


def write_result(out_dir: Path, task: ObjectTask, result: ObjectResult, data: bytes | None) -> None:
    """Store one object's outcome atomically: its shard, or its reject record."""
    if result.status == "ok":
        start = time.perf_counter()
        write_atomic(shard_path(out_dir, task.object_id), data)
        result.timings["write"] = time.perf_counter() - start
    else:
        write_reject(out_dir, task, result.reason)


def render_object(renderer, task: ObjectTask, config: RenderConfig, out_dir: Path, load_mesh) -> ObjectResult:
    """Render, encode and write one object's shard; a failure is a written reject, not an exception."""
    result, data = render_shard(renderer, task, config, load_mesh)
    write_result(out_dir, task, result, data)
    return result


class _Reject(Exception):
    """A mesh that rendered but is unusable; the message is the stored reason."""


def _describe(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0][:300]}" if lines else type(err).__name__


def write_reject(out_dir: Path, task: ObjectTask, reason: str) -> None:
    path = reject_path(out_dir, task.object_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"object_id": task.object_id, "category": task.category, "reason": reason, "unit_key": task.unit_key}
    write_atomic(path, (json.dumps(record, sort_keys=True, indent=1) + "\n").encode())


# --- what is already done ------------------------------------------------------------------

def done_units(out_dir: Path, tasks: Sequence[ObjectTask]) -> tuple[set[str], set[str]]:
    """Ids of tasks with a valid shard, and of tasks with a valid reject; removes stale files.

    Stale: a shard or reject of an object that is not in the index any more, or whose unit
    key differs (params, mesh or transform changed), or an unreadable shard; also leftover
    temporary files of runs that are no longer alive.
    """
    by_name = {shard_path(out_dir, t.object_id).name: t for t in tasks}
    shards, rejects = set(), set()
    for path in sorted(out_dir.glob(SHARD_GLOB)):
        task = by_name.get(path.name)
        metadata = shard_metadata(path)
        if task is not None and metadata is not None and metadata.get("unit_key") == task.unit_key:
            shards.add(task.object_id)
        else:
            log.info("removing stale view shard %s", path.name)
            path.unlink()
    reject_names = {reject_path(out_dir, t.object_id).name: t for t in tasks}
    for path in sorted((out_dir / REJECTS_DIR).glob("*.json")):
        task = reject_names.get(path.name)
        try:
            record = json.loads(path.read_text())
        except (OSError, ValueError):
            record = {}
        if task is not None and record.get("unit_key") == task.unit_key and task.object_id not in shards:
            rejects.add(task.object_id)
        else:
            path.unlink()
    for path in list(out_dir.glob(".*.tmp-*")) + list((out_dir / REJECTS_DIR).glob(".*.tmp-*")):
        pid = path.name.rsplit("-", 1)[-1]
        if not (pid.isdigit() and _alive(int(pid))):
            path.unlink(missing_ok=True)
    return shards, rejects


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


