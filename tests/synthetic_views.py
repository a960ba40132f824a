"""Small synthetic render outputs for the split/pack/loader tests and the loader benchmark.

A numpy ray caster draws each object as a coloured, shaded ellipsoid (axes, colours and
stripe pattern from the object's id) with an optional bright marker sphere, seen by the
protocol's cameras (random direction, radius U[1.5, 2.2], looking at the origin, hfov
49.1 deg, OpenCV frames). Views are written exactly as the render stage writes them
(CONVENTIONS.md): ``views-<part>-<nnnnn>.arrow`` plus ``manifest.json``.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

HFOV_DEG = 49.1
MARKER = np.array([0.0, 0.0, 0.45])   # marker sphere centre (object frame), on top of the ellipsoid
MARKER_RADIUS = 0.06

VIEW_SCHEMA = pa.schema([
    ("object_id", pa.string()), ("category", pa.string()), ("view", pa.int16()), ("image_size", pa.int32()),
    ("rgb_png", pa.binary()), ("mask_png", pa.binary()), ("R", pa.list_(pa.float64(), 9)),
    ("cam_pos", pa.list_(pa.float64(), 3)), ("K", pa.list_(pa.float64(), 9)), ("mask_area", pa.int32()),
    ("depth_png", pa.binary()),
])


def object_seed(object_id: str) -> int:
    return int.from_bytes(hashlib.sha256(object_id.encode()).digest()[:8], "little")


def intrinsics(size: int) -> np.ndarray:
    f = (size / 2) / np.tan(np.deg2rad(HFOV_DEG) / 2)
    return np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])


def look_at(position: np.ndarray) -> np.ndarray:
    """World-to-camera R (OpenCV: x right, y down, z forward) of a camera at ``position`` looking at 0."""
    z = -position / np.linalg.norm(position)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _hit_ellipsoid(origin, dirs, axes, centre=np.zeros(3)):
    """Ray parameter of the first hit (N,) (inf on a miss) of rays origin + s dirs with an ellipsoid."""
    o, d = (origin - centre) / axes, dirs / axes
    a, b, c = (d * d).sum(1), 2 * (o * d).sum(1), (o * o).sum() - 1
    disc = b * b - 4 * a * c
    s = (-b - np.sqrt(np.clip(disc, 0, None))) / (2 * a)
    return np.where((disc >= 0) & (s > 0), s, np.inf)


def body_axes(object_id: str) -> np.ndarray:
    """Semi-axes (3,) of the object's ellipsoid (the first draw of its generator)."""
    return np.random.default_rng(object_seed(object_id)).uniform([0.25, 0.15, 0.3], [0.5, 0.35, 0.45])


def render(object_id: str, R: np.ndarray, position: np.ndarray, size: int,
           marker: bool = True, depth: bool = False):
    """(rgb (size, size, 3) uint8 over black, mask (size, size) bool) of one object from one camera,
    plus the camera-frame depth (size, size) float (0 = background) with ``depth=True``."""
    rng = np.random.default_rng(object_seed(object_id))
    axes = rng.uniform([0.25, 0.15, 0.3], [0.5, 0.35, 0.45])
    colour_a, colour_b = rng.uniform(0.3, 1.0, 3), rng.uniform(0.1, 0.6, 3)
    stripe_dir = rng.normal(size=3)
    stripe_dir /= np.linalg.norm(stripe_dir)
    K = intrinsics(size)
    v, u = np.mgrid[0:size, 0:size] + 0.5  # pixel centres
    rays_cam = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ np.linalg.inv(K).T  # (N, 3)
    dirs = rays_cam @ R  # camera -> world (R^T applied to row vectors)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    s_body = _hit_ellipsoid(position, dirs, axes)
    s_marker = _hit_ellipsoid(position, dirs, np.full(3, MARKER_RADIUS), MARKER) if marker else np.full(u.size, np.inf)
    s = np.minimum(s_body, s_marker)
    hit = np.isfinite(s)
    points = position + dirs * np.where(hit, s, 0)[:, None]
    normals = np.where((s_marker < s_body)[:, None], (points - MARKER) / MARKER_RADIUS, points / axes ** 2)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
    light = -dirs * 0.6 + np.array([0.3, 0.2, 0.7])
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.clip((normals * light).sum(1), 0, 1)
    stripes = (np.sin(14 * points @ stripe_dir) > 0)[:, None]
    colour = np.where(stripes, colour_a, colour_b) * (0.75 + 0.25 * (points[:, 2:3] / axes[2]))
    colour = np.where((s_marker < s_body)[:, None], np.array([1.0, 1.0, 1.0]), colour * shade[:, None])
    rgb = np.where(hit[:, None], np.clip(colour, 0, 1) * 255, 0).round().astype(np.uint8)
    if depth:
        z = np.where(hit, (points - position) @ R[2], 0.0)  # camera-frame z of the hit
        return rgb.reshape(size, size, 3), hit.reshape(size, size), z.reshape(size, size)
    return rgb.reshape(size, size, 3), hit.reshape(size, size)


def cameras(object_id: str, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, position) of the protocol's n random cameras of one object."""
    rng = np.random.default_rng([seed, object_seed(object_id)])
    out = []
    for _ in range(n):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        position = d * rng.uniform(1.5, 2.2)
        out.append((look_at(position), position))
    return out


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    assert ok
    return data.tobytes()


def view_rows(object_id: str, category: str, n_views: int, size: int, seed: int = 0,
              empty_views: tuple[int, ...] = (), depth: bool = False) -> list[dict]:
    """The view records of one object (the render stage's schema); ``empty_views`` see nothing;
    ``depth=True`` stores the depth PNG (millimetres) as the render stage does with render.save_depth."""
    rows = []
    for view, (R, position) in enumerate(cameras(object_id, n_views, seed)):
        z = np.zeros((size, size))
        if view in empty_views:
            rgb, mask = np.zeros((size, size, 3), np.uint8), np.zeros((size, size), bool)
        else:
            rgb, mask, z = render(object_id, R, position, size, depth=True)
        depth_png = _png(np.clip(np.round(z * 1000.0), 0, 65535).astype(np.uint16)) if depth else None
        rows.append({"object_id": object_id, "category": category, "view": view, "image_size": size,
                     "rgb_png": _png(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)),
                     "mask_png": _png(mask.astype(np.uint8) * 255),
                     "R": R.reshape(-1).tolist(), "cam_pos": position.tolist(),
                     "K": intrinsics(size).reshape(-1).tolist(), "mask_area": int(mask.sum()), "depth_png": depth_png})
    return rows


def write_views(views_dir: Path, objects: dict[str, str], n_views: int = 6, size: int = 64, seed: int = 0,
                per_file: int = 8, empty: dict[str, tuple[int, ...]] | None = None, depth: bool = False) -> Path:
    """Write the views of ``objects`` (id -> category) as render-stage shards; returns ``views_dir``."""
    views_dir.mkdir(parents=True, exist_ok=True)
    ids = sorted(objects)
    shards = []
    for part, start in enumerate(range(0, len(ids), per_file)):
        rows = [r for i in ids[start:start + per_file]
                for r in view_rows(i, objects[i], n_views, size, seed, (empty or {}).get(i, ()), depth)]
        table = pa.Table.from_pylist(rows, schema=VIEW_SCHEMA)
        path = views_dir / f"views-part{part:05d}.arrow"
        with pa.OSFile(str(path), "wb") as sink:
            with pa.ipc.new_file(sink, VIEW_SCHEMA) as writer:
                writer.write_table(table)
        shards.append({"path": path.name, "rows": table.num_rows, "bytes": path.stat().st_size,
                       "sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
    manifest = {"format": "sacpose-views/1", "image_size": size, "views_per_object": n_views, "complete": True,
                "objects": len(ids), "shards": shards}
    (views_dir / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return views_dir


def index_rows(categories: dict[str, int], rejected: tuple[str, ...] = ()) -> list[dict]:
    """Mesh-index rows (only the columns split reads): ``categories`` maps name -> object count."""
    return [{"object_id": f"{c}_{i:04d}", "category": c, "status": "rejected" if f"{c}_{i:04d}" in rejected else "ok"}
            for c, n in sorted(categories.items()) for i in range(n)]


# --- a packed data set for the tests -------------------------------------------------------

OBJECTS = {f"{c}_{i:04d}": c for c, n in {"alpha": 3, "beta": 3, "gamma": 2, "delta": 2}.items() for i in range(n)}
TEST_CATEGORIES = ("gamma",)


def build_packed(root: Path, pack_config=None, n_views: int = 8, size: int = 64,
                 empty: dict[str, tuple[int, ...]] | None = None, depth: bool = False) -> dict[str, Path]:
    """Views of OBJECTS, their split (gamma unseen) and shards under ``root``; the paths."""
    from pipeline.pairs.packing import pack
    from pipeline.params import PackConfig, SplitConfig
    from pipeline.meshsets.splits import make_split, write_split

    root.mkdir(parents=True, exist_ok=True)
    rows = [{"object_id": o, "category": c, "status": "ok"} for o, c in OBJECTS.items()]
    write_split(make_split(rows, SplitConfig(test_categories=TEST_CATEGORIES, val_fraction=0.34)),
                root / "split.json")
    if not (root / "views").exists():
        write_views(root / "views", OBJECTS, n_views=n_views, size=size, empty=empty, depth=depth)
    config = pack_config or PackConfig(train_pairs_per_object=10, eval_pairs_per_object=8)
    pack(root / "views", root / "split.json", config, root / "shards")
    return {"root": root, "views": root / "views", "split": root / "split.json", "shards": root / "shards"}


def input_views(views_dir: Path) -> dict[tuple[str, int], dict]:
    """(object_id, view) -> record of the render-stage view shards (for round-trip checks)."""
    out = {}
    for path in sorted(views_dir.glob("views-*.arrow")):
        for row in pa.ipc.open_file(pa.memory_map(str(path))).read_all().to_pylist():
            out[(row["object_id"], row["view"])] = row
    return out


def decode_depth_png(data: bytes) -> np.ndarray:
    """(H, W) float32 depth in world units of a view's ``depth_png``: the render's encoding read back
    independently of the loader (which decodes crops: ``pipeline.pairs.shards.decode_depth_crop``)."""
    import cv2
    from pipeline.pairs.shards import DEPTH_SCALE
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED).astype(np.float32) / DEPTH_SCALE
