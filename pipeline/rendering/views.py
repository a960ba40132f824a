"""The render stage's view format: one Arrow IPC shard of views per object, and reading it back.

Layout of a views folder (``data/views/``):

- ``views-<object_id>.arrow``: one Arrow IPC file (uncompressed) per object, one record per
  view (:data:`VIEW_SCHEMA`). It is the work unit: written to a temporary file and renamed,
  so a shard exists completely or not at all. Its schema metadata holds the object id and
  a *unit key* (sha256 of the params digest, the mesh's sha256 and transform): a rerun
  keeps a shard whose key matches and re-renders (or deletes) any other.
- ``rejects/<object_id>.json``: an object that could not be rendered, with its reason
  (same unit key rule), so a rerun does not retry it and ``--part`` outputs merge.
- ``manifest.json`` and ``rejects.json``: written at the end of every run from what is on
  disk: shards with rows and sha256, params digest, counts, and whether every object is done.

Who renders a unit: :mod:`pipeline.rendering.units` (tasks, one object) and
:mod:`pipeline.rendering.executors` (the process pool, Ray tasks); a run: :mod:`pipeline.rendering.run`.
"""
from __future__ import annotations

import hashlib
import json
import re
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import cv2
import numpy as np
import pyarrow as pa

from pipeline.files import write_atomic
from pipeline.pairs.shards import DEPTH_SCALE
from render.camera import Camera
from render.config import RenderConfig

if TYPE_CHECKING:
    from pipeline.rendering.tasks import ObjectTask

FORMAT = "sacpose-views/1"
VIEW_SCHEMA = pa.schema([
    ("object_id", pa.string()), ("category", pa.string()), ("view", pa.int16()), ("image_size", pa.int32()),
    ("rgb_png", pa.binary()), ("mask_png", pa.binary()), ("R", pa.list_(pa.float64(), 9)),
    ("cam_pos", pa.list_(pa.float64(), 3)), ("K", pa.list_(pa.float64(), 9)), ("mask_area", pa.int32()),
    ("depth_png", pa.binary()),
])
SHARD_GLOB = "views-*.arrow"
REJECTS_DIR = "rejects"



def _safe_name(object_id: str) -> str:
    if re.fullmatch(r"[A-Za-z0-9_.-]{1,150}", object_id) and not object_id.startswith("."):
        return object_id
    return "x" + hashlib.sha256(object_id.encode()).hexdigest()[:32]


def shard_path(out_dir: Path, object_id: str) -> Path:
    return out_dir / f"views-{_safe_name(object_id)}.arrow"


def reject_path(out_dir: Path, object_id: str) -> Path:
    return out_dir / REJECTS_DIR / f"{_safe_name(object_id)}.json"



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


def shard_metadata(path: Path) -> dict[str, str] | None:
    """The metadata of a view shard, or None when it is not a readable shard."""
    try:
        with pa.memory_map(str(path), "r") as source:
            metadata = pa.ipc.open_file(source).schema.metadata or {}
    except (pa.ArrowInvalid, OSError):
        return None
    return {k.decode(): v.decode() for k, v in metadata.items()}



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
