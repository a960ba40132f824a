"""Zero123 ``views_release`` renders as a views source: import instead of render.

A ``views_release`` root holds one folder per Objaverse uid with ``NNN.png`` (RGBA,
transparent background) and ``NNN.npy`` (3x4 float ``[R | t]``, world to *Blender* camera:
x right, y up, looking down -z). Two stages take part, so split, pack, train and evaluate
run unchanged:

- ``meshes`` with ``meshes.lvis_annotations`` set and ``meshes.source`` the root:
  :func:`index_rows` picks ``meshes.objects_per_category`` uids of each chosen LVIS
  category (``pipeline.meshsets.objaverse.select_lvis``) and writes one index row per uid folder,
  its ``sha256`` a digest of the folder's view files, so an edited folder is imported again;
- ``render`` with ``render.backend: views_release``: the render stage's pool and shard
  writer (``pipeline.rendering.views``), with :func:`import_worker_main` in place of a renderer.
  Each folder becomes ``views-<uid>.arrow`` in exactly the render's schema: rotations in
  OpenCV axes (``R_cv = diag(1, -1, -1) @ R_blender``), mask = alpha >= 128, RGB black
  where alpha is 0 (as the renderers leave the background), ``K`` from ``render.hfov_deg``
  (49.1 deg, Zero123's 35 mm lens on a 32 mm sensor) at the PNG's size.

A folder with a missing ``.npy`` or ``.png``, a PNG that does not decode, is not square
or has no alpha, or a matrix that is not a rotation (det or orthogonality off by more than
1e-3) is a reject with the reasons, in ``rejects.json`` like a render reject.
:func:`export_views_release` writes the project's own views in the Zero123 layout: the
tests' round-trip fixture, and a way to hand our renders to tools trained on Zero123's.
"""
from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import cv2
import numpy as np
import pyarrow as pa
from tqdm import tqdm

from pipeline.files import write_atomic
from pipeline.pairs.shards import DEPTH_SCALE
from pipeline.rendering.tasks import ObjectResult, ObjectTask
from pipeline.rendering.units import write_reject
from pipeline.rendering.views import VIEW_SCHEMA, decode_mask, decode_rgb, encode_png, read_views, shard_bytes, shard_path
from render.camera import intrinsics
from render.config import RenderConfig

log = logging.getLogger(__name__)

BACKEND = "views_release"
SOURCE_PREFIX = "views_release:"  # source_path of the index rows of a views_release root
BLENDER_TO_OPENCV = np.diag([1.0, -1.0, -1.0])  # flips camera y and z: Blender (y up, -z forward) -> OpenCV
ROTATION_TOLERANCE = 1e-3
ALPHA_OBJECT = 128  # alpha at or above: object pixel (half coverage or more)
DEPTH_MIN_IOU = 0.9  # the mesh's silhouette must match a render's mask this well for its depth to be kept
VIEW_FILE = re.compile(r"(\d+)\.(png|npy)")


class ViewsReleaseError(ValueError):
    """A root or index the import cannot use at all (as opposed to one bad folder)."""


# --- the index (meshes stage) --------------------------------------------------------------

def view_files(folder: Path) -> dict[int, dict[str, Path]]:
    """{view number: {"png": path, "npy": path}} of one uid folder (either file may be absent)."""
    views: dict[int, dict[str, Path]] = defaultdict(dict)
    with os.scandir(folder) as entries:
        for entry in entries:
            match = VIEW_FILE.fullmatch(entry.name)
            if match and entry.is_file():
                views[int(match.group(1))][match.group(2)] = Path(entry.path)
    return dict(sorted(views.items()))


def folder_digest(folder: Path) -> str:
    """sha256 over the names and contents of a folder's view files: the import's content key."""
    digest = hashlib.sha256()
    for files in view_files(folder).values():
        for kind in sorted(files):
            digest.update(f"{files[kind].name}\0".encode())
            digest.update(hashlib.sha256(files[kind].read_bytes()).digest())
    return digest.hexdigest()


def uid_folders(root: Path) -> dict[str, Path]:
    """uid -> folder of every non-hidden subfolder of ``root``."""
    if not root.is_dir():
        raise ViewsReleaseError(f"meshes.source: '{root}' is not a folder (a views_release root holds one folder "
                                f"per uid)")
    with os.scandir(root) as entries:
        return {e.name: Path(e.path) for e in entries if e.is_dir() and not e.name.startswith(".")}


def looks_like_views_release(root: Path) -> bool:
    """True when the first subfolder of ``root`` holds a view: both ``NNN.png`` and ``NNN.npy``."""
    try:
        first = min((p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")), default=None)
        views = view_files(first) if first is not None else {}
    except OSError:
        return False
    return any(len(files) == 2 for files in views.values())


def index_rows(config) -> list[dict[str, Any]]:
    """Index rows (``pipeline.meshsets.index.INDEX_SCHEMA``) of the chosen uid folders of ``config.source``.

    ``config`` is the ``meshes`` section: ``lvis_annotations``, ``categories`` (empty: all),
    ``objects_per_category`` and ``seed`` choose the uids.
    """
    from pipeline.meshsets.index import index_row as _row  # the one place index rows are shaped
    from pipeline.meshsets.objaverse import load_lvis, select_lvis

    root = Path(config.source)
    folders = uid_folders(root)
    selection = select_lvis(load_lvis(config.lvis_annotations), folders, config.categories,
                            config.objects_per_category, config.seed)
    selection.log_summary(f"views_release {root}")
    rows = []
    for uid, category in tqdm(selection.objects, desc="meshes (views_release)", unit="obj", disable=None):
        folder = folders[uid]
        rows.append(_row(uid, category, SOURCE_PREFIX + folder.as_posix(), folder.as_posix(), folder_digest(folder)))
    return rows


def is_imported(row: Mapping[str, Any]) -> bool:
    return str(row.get("source_path", "")).startswith(SOURCE_PREFIX)


def check_index_backend(rows: Iterable[Mapping[str, Any]], config: RenderConfig) -> None:
    """The index and ``render.backend`` must agree: uid folders are imported, meshes rendered."""
    rows = list(rows)
    if config.backend == BACKEND and getattr(config, "executor", "pool") != "pool":
        raise ViewsReleaseError("render.backend: views_release imports with render.executor: pool (its workers "
                                "read the uid folders on this machine); set render.executor: pool")
    imported = [r["object_id"] for r in rows if is_imported(r)]
    meshes = [r["object_id"] for r in rows if not is_imported(r)]
    if config.backend == BACKEND and meshes:
        raise ViewsReleaseError(
            f"render.backend: views_release imports the uid folders of a views_release root, but the mesh index "
            f"lists {len(meshes)} meshes (e.g. {meshes[0]}); set meshes.source to the views_release root and "
            f"meshes.lvis_annotations to its LVIS annotation file")
    if config.backend != BACKEND and imported:
        raise ViewsReleaseError(
            f"render.backend: {config.backend} renders meshes, but the mesh index lists {len(imported)} "
            f"views_release folders (e.g. {imported[0]}); set render.backend: views_release to import them")


# --- one folder (render stage) -------------------------------------------------------------

class _BadView(Exception):
    """One file of a folder that cannot be imported; the message is the reason."""


def read_png(path: Path) -> np.ndarray:
    """(H, W, 4) uint8 BGRA of a view PNG, or _BadView naming the problem."""
    image = cv2.imdecode(np.fromfile(str(path), np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise _BadView(f"{path.name}: does not decode as an image")
    if image.ndim != 3 or image.shape[2] != 4:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise _BadView(f"{path.name}: no alpha channel ({channels} channel{'s' if channels > 1 else ''}; "
                       f"the mask comes from alpha)")
    if image.shape[0] != image.shape[1]:
        raise _BadView(f"{path.name}: {image.shape[1]}x{image.shape[0]} is not square")
    if image.dtype == np.uint16:
        image = ((image.astype(np.uint32) + 128) // 257).astype(np.uint8)
    return image


def read_pose(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (R, t) in OpenCV axes from a 3x4 Blender ``[R | t]``, or _BadView."""
    try:
        matrix = np.load(path, allow_pickle=False)
    except Exception as err:  # noqa: BLE001 - any unreadable file is this view's problem
        raise _BadView(f"{path.name}: unreadable ({type(err).__name__})") from None
    if matrix.shape != (3, 4) or not np.issubdtype(matrix.dtype, np.number):
        raise _BadView(f"{path.name}: shape {matrix.shape} {matrix.dtype}, expected a 3x4 [R | t]")
    matrix = matrix.astype(np.float64)
    if not np.all(np.isfinite(matrix)):
        raise _BadView(f"{path.name}: NaN or infinite values")
    R, t = matrix[:, :3], matrix[:, 3]
    det = float(np.linalg.det(R))
    drift = float(np.abs(R @ R.T - np.eye(3)).max())
    if abs(det - 1.0) > ROTATION_TOLERANCE or drift > ROTATION_TOLERANCE:
        raise _BadView(f"{path.name}: not a rotation (det {det:.4f}, max |R R^T - I| {drift:.4f}; "
                       f"tolerance {ROTATION_TOLERANCE})")
    u, _, vt = np.linalg.svd(R)  # nearest rotation: the files hold float32 rounding of an exact one
    R = u @ vt
    return BLENDER_TO_OPENCV @ R, BLENDER_TO_OPENCV @ t


def read_folder(folder: Path) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]:
    """[(view, BGRA, R_cv, t_cv)] of every view of a folder; _BadView with every problem found."""
    if not folder.is_dir():
        raise _BadView(f"{folder}: folder not found")
    files = view_files(folder)
    if not files:
        raise _BadView("no NNN.png / NNN.npy view files")
    views, problems = [], []
    for number, pair in files.items():
        stem = next(iter(pair.values())).stem  # as named on disk (000, or 0000 in other layouts)
        missing = [f"{stem}.{kind} missing" for kind in ("png", "npy") if kind not in pair]
        if missing:
            problems += missing
            continue
        try:
            image = read_png(pair["png"])
            R, t = read_pose(pair["npy"])
        except _BadView as err:
            problems.append(str(err))
            continue
        views.append((number, image, R, t))
    if problems:
        raise _BadView("; ".join(problems))
    return views


def object_mesh(folder: Path) -> Path | None:
    """The object's mesh beside its renders (Objaverse's ``<uid>.glb``, or any one mesh file), or None."""
    meshes = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".glb", ".gltf", ".obj", ".ply"))
    preferred = [p for p in meshes if p.stem == folder.name]
    return (preferred or meshes or [None])[0]


def rendered_depths(renderer_for, mesh_path: Path, views, config: RenderConfig) -> list[np.ndarray] | None:
    """Depth (H, W) per view of the object's mesh, normalised as Zero123's script normalises the scene
    (bounding-box centre at the origin, longest side 1) and drawn at each stored pose; None (logged)
    when its silhouettes do not match the renders' masks (another normalisation, or another object)."""
    from pipeline.meshsets.loading import load_normalized_parts, load_mesh, normalising_transform
    from render.camera import Camera
    from render.lighting import DEFAULT_LIGHTING

    parts = load_normalized_parts(mesh_path, normalising_transform(load_mesh(mesh_path)))
    depths = []
    for number, image, R, t in views:
        size = image.shape[0]
        camera = Camera(K=intrinsics(size, config.hfov_deg), R=R, t=t, image_size=size)
        (view,) = renderer_for(size).render(parts, [camera], DEFAULT_LIGHTING)
        mask = image[..., 3] >= ALPHA_OBJECT
        iou = (mask & view.mask).sum() / max(1, (mask | view.mask).sum())
        if iou < DEPTH_MIN_IOU:
            log.warning("%s: view %d's mesh silhouette overlaps the render's mask by IoU %.2f (< %.2f): "
                        "no depth for this object", mesh_path, number, iou, DEPTH_MIN_IOU)
            return None
        depths.append(np.where(mask, view.depth, 0.0))  # depth where the render shows the object
    return depths


def encode_imported(task: ObjectTask, views, config: RenderConfig, depths: list[np.ndarray] | None = None) -> pa.Table:
    """The Arrow table of one folder's views, in the render stage's :data:`VIEW_SCHEMA`; ``depths`` (one
    per view, world units) are stored as the render stores its own."""
    columns: dict[str, list] = defaultdict(list)
    level = config.png_compression
    for i, (number, image, R, t) in enumerate(views):
        alpha = image[..., 3]
        bgr = np.ascontiguousarray(image[..., :3])
        # the renderers' background is black; stray colour would widen pack's crop box
        bgr = cv2.bitwise_and(bgr, bgr, mask=(alpha > 0).view(np.uint8))
        mask = alpha >= ALPHA_OBJECT
        size = image.shape[0]
        columns["object_id"].append(task.object_id)
        columns["category"].append(task.category)
        columns["view"].append(number)
        columns["image_size"].append(size)
        columns["rgb_png"].append(encode_png(bgr, level))
        columns["mask_png"].append(encode_png(mask.astype(np.uint8) * 255, level, bilevel=True))
        columns["R"].append(R.reshape(-1).tolist())
        columns["cam_pos"].append((-R.T @ t).tolist())
        columns["K"].append(intrinsics(size, config.hfov_deg).reshape(-1).tolist())
        columns["mask_area"].append(int(mask.sum()))
        if depths is None:
            columns["depth_png"].append(None)
        else:
            depth = np.clip(np.round(depths[i] * DEPTH_SCALE), 0, 65535).astype(np.uint16)
            columns["depth_png"].append(encode_png(depth, level))
    return pa.table(columns, schema=VIEW_SCHEMA)


def import_object(task: ObjectTask, config: RenderConfig, out_dir: Path, depth_renderer=None) -> ObjectResult:
    """Read, convert and write one uid folder's shard; a bad folder is a written reject.

    ``depth_renderer`` (image size -> a renderer of that size, made when first needed) draws the depth
    of the object's mesh at every stored pose where the folder holds the mesh (``render.save_depth``)."""
    timings: dict[str, float] = {}
    try:
        start = time.perf_counter()
        views = read_folder(Path(task.mesh_path))
        timings["read"] = time.perf_counter() - start
        depths = None
        mesh_path = object_mesh(Path(task.mesh_path)) if config.save_depth and depth_renderer is not None else None
        if mesh_path is not None:
            start = time.perf_counter()
            try:
                depths = rendered_depths(depth_renderer, mesh_path, views, config)
            except Exception as err:  # noqa: BLE001 - a mesh that does not load costs its depth, not its views
                log.warning("%s: no depth (%s: %s)", mesh_path, type(err).__name__, str(err)[:200])
            timings["depth"] = time.perf_counter() - start
        start = time.perf_counter()
        table = encode_imported(task, views, config, depths)
        data = shard_bytes(table, task)
        timings["encode"] = time.perf_counter() - start
        start = time.perf_counter()
        write_atomic(shard_path(out_dir, task.object_id), data)
        timings["write"] = time.perf_counter() - start
        return ObjectResult(task.object_id, "ok", views=table.num_rows, bytes=len(data), timings=timings)
    except _BadView as err:
        reason = str(err)
    except OSError as err:
        reason = f"{type(err).__name__}: {err}"
    write_reject(out_dir, task, reason)
    return ObjectResult(task.object_id, "rejected", reason=reason, timings=timings)


def import_worker_main(conn, config: RenderConfig, out_dir: str, threads: int) -> None:
    """One import process of the render stage's pool (same protocol as its render workers)."""
    from pipeline.rendering.tasks import worker_name

    cv2.setNumThreads(1)  # one folder per process at a time; the pool is the parallelism
    name = worker_name()
    conn.send(("ready", ("", name)))  # no render device
    renderers: dict[int, Any] = {}

    def depth_renderer(size: int):  # a GL context only in a worker that meets a folder with its mesh
        if size not in renderers:
            from dataclasses import replace
            from render.pyrender_backend import PyrenderRenderer
            renderers[size] = PyrenderRenderer(replace(config, backend="pyrender", save_depth=True, image_size=size))
        return renderers[size]

    try:
        while True:
            task = conn.recv()
            if task is None:
                break
            result = import_object(task, config, Path(out_dir), depth_renderer)
            result.worker = name
            conn.send(("result", result))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass


# --- the project's views in the Zero123 layout ---------------------------------------------

def export_views_release(views_dir: Path, root: Path, lvis_path: Path | None = None) -> dict[str, list[str]]:
    """Write every view of ``views_dir`` as ``root/<object_id>/NNN.png`` (RGBA: RGB, alpha = mask)
    and ``NNN.npy`` (float32 3x4 world to Blender camera, as Zero123 stores it); returns the
    LVIS-style {category: object ids}, also written to ``lvis_path`` when given."""
    table = read_views(Path(views_dir))
    categories: dict[str, set[str]] = defaultdict(set)
    for record in table.select(["object_id", "category", "view", "rgb_png", "mask_png", "R", "cam_pos"]).to_pylist():
        folder = Path(root) / record["object_id"]
        folder.mkdir(parents=True, exist_ok=True)
        rgb, mask = decode_rgb(record["rgb_png"]), decode_mask(record["mask_png"])
        bgra = np.dstack([rgb[..., ::-1], mask.astype(np.uint8) * 255])
        write_atomic(folder / f"{record['view']:03d}.png", encode_png(bgra, 1))
        R = np.array(record["R"]).reshape(3, 3)
        t = -R @ np.array(record["cam_pos"])
        blender = np.hstack([BLENDER_TO_OPENCV @ R, (BLENDER_TO_OPENCV @ t)[:, None]]).astype(np.float32)
        write_atomic(folder / f"{record['view']:03d}.npy", _npy_bytes(blender))
        categories[record["category"]].add(record["object_id"])
    annotations = {c: sorted(ids) for c, ids in sorted(categories.items())}
    if lvis_path is not None:
        write_atomic(Path(lvis_path), json.dumps(annotations, indent=1) + "\n")
    return annotations


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()
