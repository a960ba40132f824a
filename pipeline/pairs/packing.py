"""Packing rendered views into query/reference pairs in Arrow shards (the pack stage's work, also
used by eval_sets for the extra mesh sets)."""
from __future__ import annotations

import json
import logging
import shutil
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np
import pyarrow as pa

from pipeline.config import to_mapping
from pipeline.meshsets.splits import SPLIT_NAMES, LeakageError, read_split
from pipeline.pairs import augment
from pipeline.pairs.selection import eval_perturbations, relative_rotation, select_pairs
from pipeline.pairs.shards import (
    BACKGROUNDS_SCHEMA,
    PAIRS_SCHEMA,
    PNG_COMPRESSION,
    SCHEMAS,
    SHARD_SCHEMA_VERSION,
    VIEWS_SCHEMA,
    decode_view,
    encode_depth,
    encode_view,
    schema_fingerprint,
    sha256_file,
    table_from_columns,
    write_manifest,
    write_table,
)
from pipeline.params import PackConfig

log = logging.getLogger("pipeline.stages.pack")


VIEW_COLUMNS = ("object_id", "category", "view", "image_size", "rgb_png", "mask_png", "R", "K", "cam_pos", "depth_png")


IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp")


BACKGROUND_PX = 256  # user backgrounds are stored with their short side at most this


class PackError(ValueError):
    """Inputs pack cannot turn into shards (missing views, category mismatch, empty split)."""


@dataclass
class ViewSource:
    """The render's view shards, memory-mapped, indexed by object."""

    tables: list[pa.Table]
    rows: dict[str, list[tuple[int, int]]]  # object_id -> [(table, row)] sorted by view

    @classmethod
    def open(cls, views_dir: Path) -> "ViewSource":
        """The shards listed in the render's ``manifest.json`` (size and sha256 checked), else ``views-*.arrow``."""
        views_dir = Path(views_dir)
        manifest_path = views_dir / "manifest.json"
        if manifest_path.is_file():
            manifest = json.loads(manifest_path.read_text())
            if not manifest.get("complete", True):
                log.warning("%s: the render is incomplete (%s objects missing); packing what exists",
                            manifest_path, manifest.get("missing", "some"))
            files = []
            for entry in manifest.get("shards", []):
                path = views_dir / entry["path"]
                intact = path.is_file() and path.stat().st_size == entry["bytes"]
                if not intact or sha256_file(path) != entry["sha256"]:
                    raise PackError(f"{path}: view shard missing or not matching {manifest_path} (rerun render)")
                files.append(path)
        else:
            files = sorted(views_dir.glob("views-*.arrow"))
        if not files:
            raise PackError(f"{views_dir}: no view shards (run the render stage first)")
        tables, keyed = [], defaultdict(list)
        for t, path in enumerate(files):
            try:
                table = pa.ipc.open_file(pa.memory_map(str(path), "r")).read_all()
            except (pa.ArrowInvalid, OSError) as err:
                raise PackError(f"{path}: not a readable Arrow IPC view shard: {err}") from None
            missing = [c for c in VIEW_COLUMNS if c not in table.column_names]
            if missing:
                raise PackError(f"{path}: view shard lacks column(s) {', '.join(missing)}")
            tables.append(table)
            for row, (object_id, view) in enumerate(zip(table.column("object_id").to_pylist(),
                                                        table.column("view").to_pylist())):
                keyed[object_id].append((view, t, row))
        rows = {}
        for object_id, entries in keyed.items():
            views = [v for v, _, _ in entries]
            if len(set(views)) != len(views):
                raise PackError(f"{views_dir}: object {object_id!r} has duplicate view numbers")
            rows[object_id] = [(t, r) for _, t, r in sorted(entries)]
        return cls(tables, rows)

    def get(self, object_id: str) -> list[dict[str, Any]]:
        """The views of one object as dicts of the VIEW_COLUMNS, sorted by view number."""
        return [{c: self.tables[t].column(c)[r].as_py() for c in VIEW_COLUMNS}
                for t, r in self.rows.get(object_id, [])]


def load_backgrounds(background_dir: str | None) -> list[tuple[str, bytes]]:
    """The user's background images as (name, PNG with short side <= BACKGROUND_PX), sorted by name."""
    if background_dir is None:
        return []
    root = Path(background_dir)
    if not root.is_dir():
        raise PackError(f"pack.background_dir: '{background_dir}' is not a folder")
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
    out = []
    for path in files:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("skipping unreadable background %s", path)
            continue
        scale = BACKGROUND_PX / min(image.shape[:2])
        if scale < 1:
            image = cv2.resize(image, (round(image.shape[1] * scale), round(image.shape[0] * scale)),
                               interpolation=cv2.INTER_AREA)
        ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
        out.append((path.relative_to(root).as_posix(), png.tobytes()))
    if not out:
        raise PackError(f"pack.background_dir: '{background_dir}' holds no readable images "
                        f"({', '.join(IMAGE_EXTENSIONS)})")
    return out


class _ShardBuffer:
    """Rows of the shard being filled: whole objects, closed at pack.shard_mb."""

    def __init__(self):
        self.views: dict[str, list] = defaultdict(list)
        self.pairs: dict[str, list] = defaultdict(list)
        self.bytes = 0

    def __len__(self) -> int:
        return len(self.views["object_id"])

    def add_object(self, object_id: str, category: str, views: list[dict[str, Any]], encoded: list[tuple],
                   pairs: np.ndarray, angles: np.ndarray, perturbations: list, first_pair_id: int) -> int:
        """Append one object's used views (each once) and its pairs (as row indices); views added."""
        row_of = {}
        for i in np.unique(pairs):  # only views some pair uses
            row_of[int(i)] = len(self)
            png, x0, y0, area, outline, depth = encoded[i]
            v = views[i]
            for key, value in (("object_id", object_id), ("category", category), ("view", v["view"]),
                               ("image_size", v["image_size"]), ("x0", x0), ("y0", y0), ("rgba", png),
                               ("R", v["R"]), ("K", v["K"]), ("cam_pos", v["cam_pos"]), ("mask_area", area),
                               ("outline", outline), ("depth", depth)):
                self.views[key].append(value)
            self.bytes += len(png)
        R = np.array([v["R"] for v in views], dtype=np.float64).reshape(-1, 3, 3)
        dR = relative_rotation(R[pairs[:, 0]], R[pairs[:, 1]])  # (P, 3, 3): R_ref @ R_query^T
        for k, ((q, r), angle, d, (pq, pr)) in enumerate(zip(pairs, angles, dR, perturbations)):
            for key, value in (("pair_id", first_pair_id + k), ("object_id", object_id), ("category", category),
                               ("query", row_of[int(q)]), ("ref", row_of[int(r)]),
                               ("query_view", views[q]["view"]), ("ref_view", views[r]["view"]),
                               ("dR", d.reshape(-1).tolist()), ("angle_deg", float(angle)),
                               ("query_theta_deg", pq.theta_deg), ("ref_theta_deg", pr.theta_deg),
                               ("query_bg", pq.bg_kind), ("ref_bg", pr.bg_kind),
                               ("query_bg_seed", pq.bg_seed), ("ref_bg_seed", pr.bg_seed)):
                self.pairs[key].append(value)
        return len(row_of)


def _encode_object(views: list[dict[str, Any]], pool: ThreadPoolExecutor, codec: str) -> list[tuple]:
    def encode(view: dict[str, Any]) -> tuple:
        rgba, x0, y0, area, outline = encode_view(view["rgb_png"], view["mask_png"], codec)
        h, w = decode_view(rgba).shape[:2]
        return rgba, x0, y0, area, outline, encode_depth(view["depth_png"], x0, y0, h, w)

    return list(pool.map(encode, views))


def pack_split(name: str, objects: Mapping[str, str], source: ViewSource, config: PackConfig,
               split_dir: Path, backgrounds: list[tuple[str, bytes]], split_digest: str) -> dict[str, Any]:
    """Write the shards and manifest of one split into ``split_dir``; returns the manifest."""
    train = name == "train"
    if train:  # training draws synthetic backgrounds: the user's images stay unseen until val/test
        backgrounds = []
    kinds = (augment.IMAGE,) if backgrounds else augment.SYNTHETIC_KINDS
    split_dir.mkdir(parents=True, exist_ok=True)
    shards, buffer = [], _ShardBuffer()
    missing, without_pairs, pair_id = [], [], 0
    n_views = 0
    limit = config.shard_mb * 2**20

    def flush():
        nonlocal buffer
        if not len(buffer):
            return
        stem = f"shard-{len(shards):05d}"
        shards.append({
            "views": write_table(split_dir / f"{stem}.views.arrow", table_from_columns(buffer.views, VIEWS_SCHEMA),
                                 VIEWS_SCHEMA),
            "pairs": write_table(split_dir / f"{stem}.pairs.arrow", pa.table(buffer.pairs, schema=PAIRS_SCHEMA),
                                 PAIRS_SCHEMA),
        })
        buffer = _ShardBuffer()

    with ThreadPoolExecutor(max_workers=2) as pool:
        for object_id, category in sorted(objects.items()):
            views = source.get(object_id)
            if not views:
                missing.append(object_id)
                continue
            wrong = sorted({v["category"] for v in views} - {category})
            if wrong:
                raise PackError(f"views of {object_id!r} have category {', '.join(wrong)} but the split says "
                                f"{category!r} (mesh index changed after render? rerun render)")
            encoded = _encode_object(views, pool, config.image_codec)
            R = np.array([v["R"] for v in views], dtype=np.float64).reshape(-1, 3, 3)
            areas = np.array([e[3] for e in encoded])
            pairs, angles = select_pairs(object_id, R, areas, config, train)
            if not len(pairs):
                without_pairs.append(object_id)
                continue
            size = sum(len(encoded[i][0]) for i in np.unique(pairs))
            if len(buffer) and buffer.bytes + size > limit:
                flush()
            perturbations = (eval_perturbations(object_id, len(pairs), config.seed, kinds) if not train
                             else [(augment.Perturbation(), augment.Perturbation())] * len(pairs))
            n_views += buffer.add_object(object_id, category, views, encoded, pairs, angles, perturbations, pair_id)
            pair_id += len(pairs)
        flush()

    if missing:
        log.warning("%s: %d objects have no rendered views and are left out: %s", name, len(missing),
                    ", ".join(missing[:10]) + (" ..." if len(missing) > 10 else ""))
    if without_pairs:
        log.warning("%s: %d objects have no valid pair (masks under pack.min_mask_px=%d or no views under "
                    "%.0f deg): %s", name, len(without_pairs), config.min_mask_px, config.max_pair_angle_deg,
                    ", ".join(without_pairs[:10]))
    if objects and not pair_id:
        raise PackError(f"{name}: none of its {len(objects)} objects gave a pair")
    background_entry = None
    if backgrounds:
        table = pa.table({"name": [n for n, _ in backgrounds], "png": [b for _, b in backgrounds]},
                         schema=BACKGROUNDS_SCHEMA)
        background_entry = write_table(split_dir / "backgrounds.arrow", table, BACKGROUNDS_SCHEMA)
    packed_objects = sorted(set(objects) - set(missing) - set(without_pairs))
    manifest = {
        "schema_version": SHARD_SCHEMA_VERSION,
        "split": name,
        "split_digest": split_digest,
        "pack": to_mapping(config),
        "schemas": {kind: schema_fingerprint(schema) for kind, schema in SCHEMAS.items()},
        "categories": sorted({objects[o] for o in packed_objects}),
        "objects": packed_objects,
        "missing_objects": sorted(missing),
        "objects_without_pairs": sorted(without_pairs),
        "counts": {"objects": len(packed_objects), "views": n_views, "pairs": pair_id, "shards": len(shards),
                   "bytes": sum(s["views"]["bytes"] + s["pairs"]["bytes"] for s in shards)},
        "shards": shards,
        "backgrounds": background_entry,
    }
    write_manifest(split_dir / "manifest.json", manifest)
    return manifest


def check_packed(manifests: Mapping[str, Mapping[str, Any]]) -> None:
    """Leakage check on what was actually packed: no val/test object or test category in train."""
    train_objects, train_categories = set(manifests["train"]["objects"]), set(manifests["train"]["categories"])
    for name in ("val", "test"):
        shared = sorted(train_objects & set(manifests[name]["objects"]))
        if shared:
            raise LeakageError(f"packed leakage: {name} objects {', '.join(shared[:5])} are also in train")
    leaked = sorted(train_categories & set(manifests["test"]["categories"]))
    if leaked:
        raise LeakageError(f"packed leakage: test categories {', '.join(leaked)} are in train")


def pack(views_dir: Path, split_path: Path, config: PackConfig, out_dir: Path) -> dict[str, dict[str, Any]]:
    """Pack every split; each split directory is built beside the old one and swapped in whole."""
    document = read_split(split_path)
    source = ViewSource.open(views_dir)
    backgrounds = load_backgrounds(config.background_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    manifests, built = {}, {}
    try:
        for name in SPLIT_NAMES:
            tmp = out_dir / f".{name}.tmp-pack"
            shutil.rmtree(tmp, ignore_errors=True)
            built[name] = tmp
            manifests[name] = pack_split(name, document["splits"][name]["objects"], source, config, tmp,
                                         backgrounds, document["digest"])
            counts = manifests[name]["counts"]
            log.info("%s: %d pairs of %d objects, %d views in %d shards (%.1f MB)", name, counts["pairs"],
                     counts["objects"], counts["views"], counts["shards"], counts["bytes"] / 2**20)
        check_packed(manifests)
    except BaseException:
        for tmp in built.values():
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    for name, tmp in built.items():
        shutil.rmtree(out_dir / name, ignore_errors=True)
        tmp.rename(out_dir / name)
    return manifests
