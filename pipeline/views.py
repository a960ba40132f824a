"""Render every usable object of the mesh index into view shards (the ``render`` stage's logic).

Layout of the output folder (``data/views/``):

- ``views-<object_id>.arrow``: one Arrow IPC file (uncompressed) per object, one record per
  view (:data:`VIEW_SCHEMA`). It is the work unit: written to a temporary file and renamed,
  so a shard exists completely or not at all. Its schema metadata holds the object id and
  a *unit key* (sha256 of the params digest, the mesh's sha256 and transform): a rerun
  keeps a shard whose key matches and re-renders (or deletes) any other.
- ``rejects/<object_id>.json``: an object that could not be rendered, with its reason
  (same unit key rule), so a rerun does not retry it and ``--part`` outputs merge.
- ``manifest.json`` and ``rejects.json``: written at the end of every run from what is on
  disk: shards with rows and sha256, params digest, counts, and whether every object is done.

Every random draw of an object comes from ``default_rng([render.seed, stable_int(object_id)])``,
so its views do not change when other objects are added, removed or split across parts.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import shutil
import time
import traceback
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
import pyarrow as pa

from pipeline.files import sha256_file, write_atomic
from pipeline.procedural import stable_int
from pipeline.shards import DEPTH_SCALE
from render.camera import Camera, sample_cameras
from render.config import RenderConfig
from render.lighting import sample_lighting

log = logging.getLogger(__name__)

FORMAT = "sacpose-views/1"
VIEW_SCHEMA = pa.schema([
    ("object_id", pa.string()), ("category", pa.string()), ("view", pa.int16()), ("image_size", pa.int32()),
    ("rgb_png", pa.binary()), ("mask_png", pa.binary()), ("R", pa.list_(pa.float64(), 9)),
    ("cam_pos", pa.list_(pa.float64(), 3)), ("K", pa.list_(pa.float64(), 9)), ("mask_area", pa.int32()),
    ("depth_png", pa.binary()),
])
SHARD_GLOB = "views-*.arrow"
REJECTS_DIR = "rejects"


# --- tasks ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class ObjectTask:
    """One usable object of the mesh index and where its outputs go."""

    object_id: str
    category: str
    mesh_path: str
    transform: tuple[float, ...]
    mesh_sha256: str
    unit_key: str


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


def _safe_name(object_id: str) -> str:
    if re.fullmatch(r"[A-Za-z0-9_.-]{1,150}", object_id) and not object_id.startswith("."):
        return object_id
    return "x" + hashlib.sha256(object_id.encode()).hexdigest()[:32]


def shard_path(out_dir: Path, object_id: str) -> Path:
    return out_dir / f"views-{_safe_name(object_id)}.arrow"


def reject_path(out_dir: Path, object_id: str) -> Path:
    return out_dir / REJECTS_DIR / f"{_safe_name(object_id)}.json"


# --- one object ----------------------------------------------------------------------------

def object_rng(seed: int, object_id: str) -> np.random.Generator:
    return np.random.default_rng([seed, stable_int(object_id)])


def object_setup(config: RenderConfig, object_id: str):
    """The cameras and lighting of one object: independent child streams of its generator."""
    camera_rng, light_rng = object_rng(config.seed, object_id).spawn(2)
    cameras = sample_cameras(camera_rng, config.views_per_object, config.image_size, config.hfov_deg,
                             config.radius_range, config.elevation_range_deg, config.roll_range_deg)
    lighting = sample_lighting(light_rng, config.light_intensity_range, config.light_elevation_range_deg,
                               config.ambient_range)
    return cameras, lighting


def encode_png(image: np.ndarray, level: int, bilevel: bool = False) -> bytes:
    # zlib's RLE strategy: a little faster than the default and ~20% smaller on renders.
    params = [cv2.IMWRITE_PNG_COMPRESSION, level, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
    if bilevel:
        params += [cv2.IMWRITE_PNG_BILEVEL, 1]
    ok, data = cv2.imencode(".png", image, params)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()


def encode_views(task: ObjectTask, cameras: Sequence[Camera], views, config: RenderConfig) -> pa.Table:
    """The Arrow table of one object's views (PNG-encoded images)."""
    columns: dict[str, list] = defaultdict(list)
    level = config.png_compression
    for i, (camera, view) in enumerate(zip(cameras, views)):
        columns["object_id"].append(task.object_id)
        columns["category"].append(task.category)
        columns["view"].append(i)
        columns["image_size"].append(config.image_size)
        columns["rgb_png"].append(encode_png(cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR), level))  # cv2 wants BGR
        columns["mask_png"].append(encode_png(view.mask.astype(np.uint8) * 255, level, bilevel=True))
        columns["R"].append(camera.R.reshape(-1).tolist())
        columns["cam_pos"].append(camera.position.tolist())
        columns["K"].append(camera.K.reshape(-1).tolist())
        columns["mask_area"].append(int(view.mask.sum()))
        if view.depth is not None:
            depth = np.clip(np.round(view.depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
            columns["depth_png"].append(encode_png(depth, level))
        else:
            columns["depth_png"].append(None)
    return pa.table(columns, schema=VIEW_SCHEMA)


def shard_bytes(table: pa.Table, task: ObjectTask) -> bytes:
    metadata = {"format": FORMAT, "object_id": task.object_id, "unit_key": task.unit_key,
                "rows": str(table.num_rows)}
    schema = table.schema.with_metadata(metadata)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_file(sink, schema) as writer:
        writer.write_table(table.replace_schema_metadata(metadata))
    return sink.getvalue().to_pybytes()


@dataclass
class ObjectResult:
    object_id: str
    status: str  # "ok" | "rejected"
    reason: str = ""
    views: int = 0
    bytes: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    worker: str = ""  # which process rendered it ("host:pid"), for logs and the retry test


def render_shard(renderer, task: ObjectTask, config: RenderConfig, load_mesh) -> tuple[ObjectResult, bytes | None]:
    """Render and encode one object: (result, shard bytes), or a rejected result and None.

    Writes nothing, so an executor decides who writes (the pool's workers write their own;
    the Ray driver writes what its tasks return). A failure is a reject, not an exception.
    """
    timings: dict[str, float] = {}
    try:
        start = time.perf_counter()
        mesh = load_mesh(task.mesh_path, task.transform)
        if len(mesh.faces) > config.max_faces:
            raise _Reject(f"{len(mesh.faces)} faces exceed render.max_faces={config.max_faces}")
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

def shard_metadata(path: Path) -> dict[str, str] | None:
    """The metadata of a view shard, or None when it is not a readable shard."""
    try:
        with pa.memory_map(str(path), "r") as source:
            metadata = pa.ipc.open_file(source).schema.metadata or {}
    except (pa.ArrowInvalid, OSError):
        return None
    return {k.decode(): v.decode() for k, v in metadata.items()}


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


# --- a run -------------------------------------------------------------------------------

class RenderError(RuntimeError):
    """The stage cannot render at all (no renderer, every worker failing to start, no cluster)."""


@dataclass
class RunSummary:
    rendered: int = 0
    rejected: int = 0
    skipped: int = 0
    views: int = 0
    bytes: int = 0
    seconds: float = 0.0
    startup: float = 0.0  # pool: until the slowest worker was ready; ray: connecting to (or starting) Ray
    workers: int = 0  # pool processes, or Ray task slots of the cluster
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    rejects: list[tuple[str, str]] = field(default_factory=list)
    executor: str = "pool"
    devices: dict[str, int] = field(default_factory=dict)  # worker device description -> workers using it

    @property
    def views_per_second(self) -> float:
        return self.views / self.seconds if self.seconds > 0 else 0.0

    def add(self, result: ObjectResult) -> None:
        """Count one finished object."""
        if result.status == "ok":
            self.rendered += 1
            self.views += result.views
            self.bytes += result.bytes
        else:
            self.rejected += 1
            self.rejects.append((result.object_id, result.reason))
            log.warning("rejected %s: %s", result.object_id, result.reason)
        for key, value in result.timings.items():
            self.timings[key] += value


def __getattr__(name: str):
    # The executors moved to pipeline.executors; `from pipeline.views import run_pool` still works.
    if name in ("run_pool", "run_ray"):
        from pipeline import executors
        return getattr(executors, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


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
                 progress: bool = True) -> tuple[RunSummary, dict[str, Any]]:
    """Render the objects of ``part`` that are not done yet, then rewrite the manifest."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / REJECTS_DIR).mkdir(exist_ok=True)
    tasks = make_tasks(rows, config)
    shards, rejects = done_units(out_dir, tasks)
    mine = select_part(tasks, part)
    todo = [t for t in mine if t.object_id not in shards and t.object_id not in rejects]
    if workers is None:
        workers = config.workers or len(os.sched_getaffinity(0))
    from pipeline.executors import run_pool, run_ray  # they import this module

    if config.executor == "ray":
        log.info("render: %d objects in the index, %d in part %d/%d, %d already done, %d to render as Ray tasks "
                 "(%s)", len(tasks), len(mine), part[0], part[1], len(mine) - len(todo), len(todo), config.backend)
        summary = run_ray(todo, config, out_dir, local_cpus=workers, progress=progress)
    else:
        workers = max(1, min(workers, len(todo))) if todo else 0
        log.info("render: %d objects in the index, %d in part %d/%d, %d already done, %d to render with %d %s "
                 "worker(s)", len(tasks), len(mine), part[0], part[1], len(mine) - len(todo), len(todo), workers,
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


# --- reading views back --------------------------------------------------------------------

def read_views(out_dir: Path, object_ids: Iterable[str] | None = None) -> pa.Table:
    """All views (or those of ``object_ids``) listed in ``out_dir/manifest.json``, as one table."""
    manifest = json.loads((out_dir / "manifest.json").read_text())
    wanted = None if object_ids is None else set(object_ids)
    tables = []
    for shard in manifest["shards"]:
        if wanted is not None and shard["object_id"] not in wanted:
            continue
        with pa.memory_map(str(out_dir / shard["path"]), "r") as source:
            tables.append(pa.ipc.open_file(source).read_all().replace_schema_metadata(None))
    return pa.concat_tables(tables) if tables else VIEW_SCHEMA.empty_table()


def decode_rgb(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an ``rgb_png`` value."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("not a decodable PNG")
    return np.ascontiguousarray(image[..., ::-1])


def decode_mask(data: bytes) -> np.ndarray:
    """(H, W) bool of a ``mask_png`` value."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ValueError("not a decodable PNG")
    return image > 127


def decode_depth(data: bytes) -> np.ndarray:
    """(H, W) float32 depth in world units (0 = background) of a ``depth_png`` value."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError("not a decodable PNG")
    return image.astype(np.float32) / DEPTH_SCALE


def contact_sheet_from_views(out_dir: Path, path: Path, objects: int = 12, views: int = 6) -> Path:
    """A PNG of ``objects`` objects (one per category first): per row an object's views, each beside its mask."""
    from render.contact_sheet import contact_sheet

    manifest = json.loads((out_dir / "manifest.json").read_text())
    by_category: dict[str, list[str]] = defaultdict(list)
    for shard in manifest["shards"]:
        by_category[shard["category"]].append(shard["object_id"])
    ids = []  # round-robin over categories, so the sheet shows each of them
    for rank in range(max((len(v) for v in by_category.values()), default=0)):
        ids += [members[rank] for _, members in sorted(by_category.items()) if rank < len(members)]
    ids = ids[:objects]
    table = read_views(out_dir, ids)
    rows: dict[str, list] = defaultdict(list)
    for object_id, view, rgb_png, mask_png in zip(*(table.column(c).to_pylist()
                                                    for c in ("object_id", "view", "rgb_png", "mask_png"))):
        if view < views:
            rows[object_id].append((decode_rgb(rgb_png), decode_mask(mask_png)))
    image = contact_sheet([(object_id, rows[object_id]) for object_id in ids])
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, encode_png(image[..., ::-1], 3))
    return path
