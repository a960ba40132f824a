"""Packed shards: the on-disk layout of ``data/shards/{train,val,test}/``, and its checks.

Layout of one split directory::

    manifest.json                 schema version, counts, and per file: rows, bytes, sha256
    shard-00000.views.arrow       one row per view (image bytes), Arrow IPC, uncompressed
    shard-00000.pairs.arrow       one row per pair: indices into that shard's views file
    ...
    backgrounds.arrow             only with pack.background_dir: the user's background images

Why views and pairs are separate tables: a view appears in several pairs (train: 24
pairs over 12 views, each view in about 4 of them), so storing an image per pair would
copy every image several times. Each view's image is stored once per shard and a pair is
two row numbers plus its ground truth and fixed perturbation (about 100 bytes). All pairs
of an object live in the shard that holds its views, so a shard is self-contained and a
reader needs exactly one mapping per shard. Arrow IPC without compression is memory-mapped
and sliced without copying: reading an image is an offset lookup in the mapped file.

Why the stored image is not the render's PNG as is: pack re-encodes each view once as an
RGBA PNG of the object's bounding box (render over black, mask as alpha), with the box
offset (x0, y0). Outside that box the render is black and the mask empty, which is what
the loader's warp fills in, so the loader's output is identical to working on the full
render, with one PNG decode per view instead of two and only the object's pixels to
inflate; the mask's outline (convex hull of its pixel corners, a few dozen integers) is
stored too, so the crop box needs no pass over the mask (``bench/loader.py`` measures the
effect against a folder of the render's PNG files).

A file whose size, sha256, row count or schema does not match the manifest raises
:class:`ShardError` naming the file; readers check size, schema and rows on every open
(cheap) and the sha256 when asked (``verify_split``), so nothing reads silently from a
truncated or foreign file.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pyarrow as pa

from pipeline.files import atomic_path, sha256_file, write_atomic
from sacpose.image_geometry import mask_outline

SHARD_SCHEMA_VERSION = 3  # 3: optional "depth" crops; 2: view crops as "rgba" in either codec (1 had PNG-only "rgba_png")
PNG_COMPRESSION = 3  # zlib level: decode speed is the same for 1..9, level 3 is ~3% smaller than 1
# View crop codecs (pack.image_codec). lz4: b"RGBA", uint32 height, width (little-endian), then the
# LZ4 frame of the raw RGBA bytes. On the default crops it is 1.6x the size of PNG and decodes 9x
# faster (0.021 vs 0.184 ms a view); png: an RGBA PNG, the smallest.
LZ4_MAGIC = b"RGBA"
DEPTH_MAGIC = b"DPTH"  # an LZ4 frame of a uint16 depth crop
DEPTH_SCALE = 1000.0  # depth units per world unit (object longest side = 1 -> millimetres), as the render stores it
_LZ4 = pa.Codec("lz4")

VIEWS_SCHEMA = pa.schema([
    ("object_id", pa.string()),
    ("category", pa.string()),
    ("view", pa.int16()),
    ("image_size", pa.int32()),          # side of the full square render
    ("x0", pa.int32()),                  # where the stored crop's pixel (0, 0) lies in the render
    ("y0", pa.int32()),
    ("rgba", pa.binary()),               # RGBA of the object's box (LZ4 or PNG): render over black, alpha = mask
    ("R", pa.list_(pa.float64(), 9)),    # row-major world-to-camera (OpenCV)
    ("K", pa.list_(pa.float64(), 9)),
    ("cam_pos", pa.list_(pa.float64(), 3)),
    ("mask_area", pa.int32()),
    ("outline", pa.list_(pa.int32())),   # convex hull of the mask's pixel corners, u0 v0 u1 v1 ... (render px)
    ("depth", pa.binary()),              # camera-frame z of the same box, uint16 mm in an LZ4 frame; empty if not rendered
], metadata={"sacpose.table": "views", "sacpose.schema_version": str(SHARD_SCHEMA_VERSION)})

PAIRS_SCHEMA = pa.schema([
    ("pair_id", pa.int64()),             # unique within the split
    ("object_id", pa.string()),
    ("category", pa.string()),
    ("query", pa.int32()),               # row of the query view in this shard's views file
    ("ref", pa.int32()),
    ("query_view", pa.int16()),
    ("ref_view", pa.int16()),
    ("dR", pa.list_(pa.float64(), 9)),   # R_ref @ R_query^T of the cameras, before perturbations
    ("angle_deg", pa.float64()),         # geodesic angle of dR
    ("query_theta_deg", pa.float64()),   # fixed in-plane turn (test/val); 0 in train
    ("ref_theta_deg", pa.float64()),
    ("query_bg", pa.int8()),             # fixed background kind (pipeline.pairs.augment); 0 = none
    ("ref_bg", pa.int8()),
    ("query_bg_seed", pa.int64()),
    ("ref_bg_seed", pa.int64()),
], metadata={"sacpose.table": "pairs", "sacpose.schema_version": str(SHARD_SCHEMA_VERSION)})

BACKGROUNDS_SCHEMA = pa.schema([
    ("name", pa.string()),
    ("png", pa.binary()),                # RGB PNG, short side at most BACKGROUND_PX
], metadata={"sacpose.table": "backgrounds", "sacpose.schema_version": str(SHARD_SCHEMA_VERSION)})

SCHEMAS = {"views": VIEWS_SCHEMA, "pairs": PAIRS_SCHEMA, "backgrounds": BACKGROUNDS_SCHEMA}


class ShardError(ValueError):
    """A shard file that does not match its manifest (missing, truncated, altered, wrong schema)."""


def schema_fingerprint(schema: pa.Schema) -> str:
    """sha256 of the serialised schema (fields, types and metadata)."""
    return hashlib.sha256(schema.serialize().to_pybytes()).hexdigest()


# --- encoding one view ------------------------------------------------------------------------

def decode_png(data, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    array = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if array is None:
        raise ValueError("not a decodable PNG")
    return array


def encode_rgba(rgba: np.ndarray, codec: str = "lz4") -> bytes:
    """(h, w, 4) uint8 RGBA -> stored bytes in ``codec`` ("lz4" or "png"); :func:`decode_view` reverses it."""
    if codec == "lz4":
        h, w = rgba.shape[:2]
        header = LZ4_MAGIC + np.array([h, w], dtype="<u4").tobytes()
        return header + _LZ4.compress(np.ascontiguousarray(rgba).tobytes(), asbytes=True)
    if codec == "png":
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA),
                               [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        if not ok:
            raise ValueError("PNG encoding failed")
        return png.tobytes()
    raise ValueError(f"unknown image codec {codec!r} (known: lz4, png)")


def encode_view(rgb_png: bytes, mask_png: bytes, codec: str = "lz4") -> tuple[bytes, int, int, int, list[int]]:
    """A render's RGB and mask PNGs as (RGBA of the object's box in ``codec``, x0, y0, mask pixels, outline).

    The box covers every non-black pixel and every mask pixel, so nothing outside it
    differs from "black, no object". An empty view is a 1x1 transparent pixel at (0, 0).
    ``outline`` is :func:`sacpose.image_geometry.mask_outline` of the mask, flattened: the
    loader's crop box comes from it without another pass over the mask.
    """
    bgr = decode_png(rgb_png, cv2.IMREAD_COLOR)  # (H, W, 3) BGR
    mask = decode_png(mask_png, cv2.IMREAD_GRAYSCALE) > 0  # 1-bit or 8-bit, 255 = object
    if mask.shape != bgr.shape[:2]:
        raise ValueError(f"mask {mask.shape} and image {bgr.shape[:2]} differ in size")
    alpha = mask.astype(np.uint8) * 255
    # non-black as the OR of the three planes: 0.15 ms a 256 px view against 2.6 for bgr.max(axis=2) > 0
    covered = bgr[..., 0] | bgr[..., 1] | bgr[..., 2] | mask.view(np.uint8)  # (H, W) uint8, 0 = nothing
    x, y, w, h = cv2.boundingRect(covered)
    if w == 0 or h == 0:
        x, y, w, h = 0, 0, 1, 1
    rgba = np.dstack([cv2.cvtColor(bgr[y:y + h, x:x + w], cv2.COLOR_BGR2RGB), alpha[y:y + h, x:x + w]])
    outline = mask_outline(alpha[y:y + h, x:x + w], (x, y))  # integer pixel corners
    return encode_rgba(rgba, codec), x, y, int(mask.sum()), outline.round().astype(np.int64).reshape(-1).tolist()


def encode_depth(depth_png: bytes | None, x0: int, y0: int, h: int, w: int) -> bytes:
    """A render's 16-bit depth PNG cropped to the view's box (h, w at x0, y0), LZ4-framed; b"" for no depth."""
    if not depth_png:
        return b""
    depth = decode_png(depth_png, cv2.IMREAD_UNCHANGED)
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise ValueError(f"depth PNG must be 16-bit single-channel, got {depth.dtype} {depth.shape}")
    crop = np.ascontiguousarray(depth[y0:y0 + h, x0:x0 + w])
    header = DEPTH_MAGIC + np.array([crop.shape[0], crop.shape[1]], dtype="<u4").tobytes()
    return header + _LZ4.compress(crop.tobytes(), asbytes=True)


def decode_depth_crop(data) -> np.ndarray | None:
    """(h, w) float32 camera-frame depth in world units (0 = background) of a stored ``depth``, or None if empty."""
    if len(data) == 0:
        return None
    head = bytes(data[:12])
    if head[:4] != DEPTH_MAGIC:
        raise ValueError("stored depth is not an LZ4 uint16 crop")
    h, w = (int(v) for v in np.frombuffer(head[4:12], dtype="<u4"))
    raw = _LZ4.decompress(data[12:], decompressed_size=h * w * 2, asbytes=True)
    return np.frombuffer(raw, dtype=np.uint16).reshape(h, w).astype(np.float32) / DEPTH_SCALE


def decode_view(data) -> np.ndarray:
    """(h, w, 4) uint8 RGBA of a stored view crop (alpha = mask), in either codec."""
    head = bytes(data[:12])
    if head[:4] == LZ4_MAGIC:
        h, w = (int(v) for v in np.frombuffer(head[4:12], dtype="<u4"))
        try:
            raw = _LZ4.decompress(data[12:], decompressed_size=h * w * 4, asbytes=True)
        except (OSError, ValueError) as err:
            raise ValueError(f"stored view is not a valid LZ4 RGBA crop ({h}x{w}): {err}") from None
        return np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 4)
    bgra = decode_png(data, cv2.IMREAD_UNCHANGED)
    if bgra.ndim != 3 or bgra.shape[2] != 4:
        raise ValueError(f"stored view is not RGBA: shape {bgra.shape}")
    return cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA)


# --- writing -------------------------------------------------------------------------------

def table_from_columns(columns: Mapping[str, list], schema: pa.Schema) -> pa.Table:
    """``pa.table(columns, schema=schema)``, with each binary column laid out from one join of its
    values: 27 us a 17 KB view crop against 313 for Arrow's builder (the same array)."""
    arrays = []
    for f in schema:
        values = columns[f.name]
        total = sum(len(v) for v in values) if f.type == pa.binary() else None
        if total is not None and total < 2**31 and all(isinstance(v, bytes) for v in values):
            offsets = np.zeros(len(values) + 1, dtype=np.int32)
            np.cumsum([len(v) for v in values], out=offsets[1:])
            arrays.append(pa.Array.from_buffers(pa.binary(), len(values),
                                                [None, pa.py_buffer(offsets), pa.py_buffer(b"".join(values))]))
        else:
            arrays.append(pa.array(values, type=f.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def write_table(path: Path, table: pa.Table, schema: pa.Schema) -> dict[str, Any]:
    """Write ``table`` as one uncompressed Arrow IPC record batch; returns its manifest entry.

    One batch, no compression, no timestamps: the bytes depend only on the rows.
    """
    table = table.cast(schema).combine_chunks()
    with atomic_path(path) as tmp, pa.OSFile(str(tmp), "wb") as sink:
        with pa.ipc.new_file(sink, schema, options=pa.ipc.IpcWriteOptions(compression=None)) as writer:
            for batch in table.to_batches(max_chunksize=max(table.num_rows, 1)):
                writer.write_batch(batch)
    return {"file": path.name, "rows": table.num_rows, "bytes": path.stat().st_size, "sha256": sha256_file(path)}


def write_manifest(path: Path, manifest: Mapping[str, Any]) -> None:
    write_atomic(path, json.dumps(manifest, indent=1, sort_keys=True) + "\n")


# --- reading and checking ------------------------------------------------------------------

def read_manifest(split_dir: Path) -> dict[str, Any]:
    path = Path(split_dir) / "manifest.json"
    if not path.is_file():
        raise ShardError(f"{path}: manifest not found (run `python -m pipeline.stages.pack`)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ShardError(f"{path}: not valid JSON: {err}") from None
    if manifest.get("schema_version") != SHARD_SCHEMA_VERSION:
        raise ShardError(f"{path}: schema_version {manifest.get('schema_version')!r}, this code reads "
                         f"{SHARD_SCHEMA_VERSION} (repack with `dvc repro pack`)")
    for kind, schema in SCHEMAS.items():
        if manifest.get("schemas", {}).get(kind) != schema_fingerprint(schema):
            raise ShardError(f"{path}: the {kind} schema of the manifest differs from this code's (repack)")
    return manifest


def manifest_files(manifest: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """(kind, entry) of every file a manifest lists."""
    files = [(kind, shard[kind]) for shard in manifest["shards"] for kind in ("views", "pairs")]
    if manifest.get("backgrounds"):
        files.append(("backgrounds", manifest["backgrounds"]))
    return files


def open_table(split_dir: Path, entry: Mapping[str, Any], kind: str, check_sha256: bool = False) -> pa.Table:
    """Memory-map one listed file and check it against its manifest entry; zero-copy table.

    Size, schema and row count are checked on every open; ``check_sha256`` also hashes it.
    """
    path = Path(split_dir) / entry["file"]
    if not path.is_file():
        raise ShardError(f"{path}: shard listed in the manifest is missing")
    size = path.stat().st_size
    if size != entry["bytes"]:
        raise ShardError(f"{path}: shard is {size} bytes, the manifest says {entry['bytes']} (truncated or rewritten)")
    if check_sha256 and sha256_file(path) != entry["sha256"]:
        raise ShardError(f"{path}: shard sha256 does not match the manifest (corrupted or altered)")
    try:
        reader = pa.ipc.open_file(pa.memory_map(str(path), "r"))
        table = reader.read_all()
    except (pa.ArrowInvalid, OSError) as err:
        raise ShardError(f"{path}: not a readable Arrow IPC shard: {err}") from None
    if not table.schema.equals(SCHEMAS[kind], check_metadata=True):
        raise ShardError(f"{path}: schema does not match the {kind} schema of manifest version "
                         f"{SHARD_SCHEMA_VERSION}: {table.schema}")
    if table.num_rows != entry["rows"]:
        raise ShardError(f"{path}: shard has {table.num_rows} rows, the manifest says {entry['rows']}")
    return table


def verify_split(split_dir: Path) -> dict[str, Any]:
    """Check every file of a split directory against its manifest (sha256 included); the manifest."""
    manifest = read_manifest(split_dir)
    for kind, entry in manifest_files(manifest):
        open_table(split_dir, entry, kind, check_sha256=True)
    return manifest


def binary_column(table: pa.Table, name: str) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (n+1,) int64, data uint8) views of a one-chunk binary column, without copying.

    Row i's bytes are ``data[offsets[i]:offsets[i + 1]]`` (a numpy view into the mapping).
    """
    column = table.column(name)
    if column.num_chunks != 1:
        column = pa.chunked_array([pa.concat_arrays(column.chunks)])
    array = column.chunk(0)
    _, offsets_buf, data_buf = array.buffers()
    offsets = np.frombuffer(offsets_buf, dtype=np.int32)[array.offset:array.offset + len(array) + 1]
    data = np.frombuffer(data_buf, dtype=np.uint8) if data_buf is not None else np.zeros(0, np.uint8)
    return offsets.astype(np.int64), data
