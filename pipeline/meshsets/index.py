"""The mesh index (``data/meshes/index.parquet``): its schema, and writing and reading it.

A format module of its own, so that a stage that only reads the index (split, render) does
not depend on how mesh sets are discovered and validated (:mod:`pipeline.meshsets.sources`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.files import atomic_path

INDEX_SCHEMA = pa.schema([
    ("object_id", pa.string()), ("category", pa.string()), ("source_path", pa.string()),
    ("mesh_path", pa.string()), ("sha256", pa.string()), ("n_vertices", pa.int64()),
    ("n_faces", pa.int64()), ("extent_x", pa.float64()), ("extent_y", pa.float64()),
    ("extent_z", pa.float64()), ("transform", pa.list_(pa.float64(), 16)),
    ("status", pa.string()), ("reason", pa.string()),
])


def write_index(table: pa.Table, path: Path) -> None:
    """Write the index atomically; parquet bytes depend only on the rows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", use_dictionary=False, write_statistics=False)


def read_index(path: Path, only_ok: bool = True) -> list[dict]:
    rows = pq.read_table(path).to_pylist()
    return [r for r in rows if r["status"] == "ok"] if only_ok else rows


def index_row(obj_id: str, category: str, source: str, mesh_path: str, sha: str, mesh=None,
              transform=None, reason: str = "") -> dict:
    """One row of INDEX_SCHEMA: a usable mesh (with its normalising transform) or a rejected one (reason)."""
    extents = (np.zeros(3) if mesh is None else
               (mesh.vertices.max(axis=0) - mesh.vertices.min(axis=0)) @ np.abs(transform[:3, :3]).T)
    return {"object_id": obj_id, "category": category, "source_path": source, "mesh_path": mesh_path,
            "sha256": sha, "n_vertices": 0 if mesh is None else len(mesh.vertices),
            "n_faces": 0 if mesh is None else len(mesh.faces),
            "extent_x": float(extents[0]), "extent_y": float(extents[1]), "extent_z": float(extents[2]),
            "transform": (np.eye(4) if transform is None else transform).reshape(-1).tolist(),
            "status": "rejected" if reason else "ok", "reason": reason}
