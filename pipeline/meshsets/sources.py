"""Mesh sets: discover objects, validate and normalise them, and write the mesh index.

A mesh set is the embedded procedural set (``source: procedural``), a folder laid out as
``ROOT/<category>/<object file or folder>`` (ShapeNet's ``models/model_normalized.obj``
included), or a CSV manifest ``object_id,category,path``. Every object becomes one row of
``data/meshes/index.parquet``; a bad object is a ``rejected`` row with its reason, never a
crash. Normalisation follows the protocol: bounding-box centre at the origin, longest side 1.
"""
from __future__ import annotations

import csv
import hashlib
import logging
import multiprocessing
import os
import re
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import trimesh
from tqdm import tqdm

from pipeline.meshsets import procedural
from pipeline.files import sha256_file, write_atomic
from pipeline.meshsets.loading import MESH_EXTENSIONS, MeshSetError, RejectedMesh, load_mesh, mesh_files, normalising_transform
from pipeline.meshsets.index import INDEX_SCHEMA, index_row

if TYPE_CHECKING:  # render workers import this module: keep torch (via params) out of them
    from pipeline.params import MeshesConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceObject:
    object_id: str
    category: str
    path: Path


# --- discovery -----------------------------------------------------------------------------

def _sanitise(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", text).strip("-") or "object"


def _object_file(entry: Path) -> Path:
    """The mesh of one object entry: a file, a folder's one mesh file, or the folder itself when it
    holds several (every one of them is a part of the object)."""
    if entry.is_file():
        return entry
    shapenet = entry / "models" / "model_normalized.obj"
    if shapenet.is_file():
        return shapenet
    candidates = mesh_files(entry)
    # A folder without a mesh is kept as its own path and rejected with a reason later.
    return candidates[0] if len(candidates) == 1 else entry


def discover_folder(root: Path) -> list[SourceObject]:
    """Objects of a ``ROOT/<category>/<object>`` folder, sorted by category then name."""
    objects, seen = [], set()
    for category_dir in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        for entry in sorted(p for p in category_dir.iterdir() if not p.name.startswith(".")):
            if entry.is_file() and entry.suffix.lower() in (".mtl", ".png", ".jpg", ".jpeg", ".bin", ".txt", ".json"):
                continue  # a companion file of a mesh next to it
            object_id = _sanitise(f"{category_dir.name}_{entry.stem if entry.is_file() else entry.name}")
            if object_id in seen:
                object_id = _sanitise(f"{category_dir.name}_{entry.name}")
            seen.add(object_id)
            objects.append(SourceObject(object_id, category_dir.name, _object_file(entry)))
    return objects


def discover_manifest(manifest: Path) -> list[SourceObject]:
    """Objects of a CSV manifest with columns object_id,category,path (relative to the CSV)."""
    with manifest.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"object_id", "category", "path"} - set(reader.fieldnames or ())
        if missing:
            raise MeshSetError(f"{manifest}: manifest lacks column(s) {', '.join(sorted(missing))}; "
                               f"expected object_id,category,path")
        objects = []
        for line, row in enumerate(reader, start=2):
            if not row["object_id"] or not row["category"] or not row["path"]:
                raise MeshSetError(f"{manifest}:{line}: empty object_id, category or path")
            path = Path(row["path"])
            objects.append(SourceObject(row["object_id"], row["category"],
                                        path if path.is_absolute() else manifest.parent / path))
    ids = Counter(o.object_id for o in objects)
    duplicates = sorted(i for i, n in ids.items() if n > 1)
    if duplicates:
        raise MeshSetError(f"{manifest}: duplicate object_id(s) {', '.join(duplicates[:5])}")
    return sorted(objects, key=lambda o: (o.category, o.object_id))


# --- loading and validation ----------------------------------------------------------------


def validate(mesh: trimesh.Trimesh, config: MeshesConfig) -> None:
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise RejectedMesh("empty mesh (no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise RejectedMesh("NaN or infinite vertex coordinates")
    if len(mesh.faces) > config.max_faces:
        raise RejectedMesh(f"{len(mesh.faces)} faces exceed meshes.max_faces={config.max_faces}")
    used = mesh.vertices[np.unique(mesh.faces)]
    if float(np.max(used.max(axis=0) - used.min(axis=0))) <= 1e-9:
        raise RejectedMesh("zero extent (all vertices coincide)")


def folder_sha256(folder: Path) -> str:
    """One digest of every file of an object folder (parts, materials, textures) and their names."""
    lines = [f"{p.relative_to(folder).as_posix()}\t{sha256_file(p)}" for p in sorted(folder.rglob("*")) if p.is_file()]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def index_external(obj: SourceObject, config: MeshesConfig) -> dict:
    """One index row for a user mesh, referenced in place with its normalising transform."""
    path, source = obj.path, str(obj.path)
    parts = mesh_files(path) if path.is_dir() else [path]
    if not parts or not all(p.is_file() for p in parts):
        return index_row(obj.object_id, obj.category, source, source, "", reason="no mesh file found")
    sha = sha256_file(path) if path.is_file() else folder_sha256(path)
    size_mb = sum(p.stat().st_size for p in parts) / 2**20
    if size_mb > config.max_file_mb:
        return index_row(obj.object_id, obj.category, source, source, sha,
                    reason=f"file is {size_mb:.1f} MB, over meshes.max_file_mb={config.max_file_mb}")
    if path.is_file() and path.suffix.lower() not in MESH_EXTENSIONS:
        return index_row(obj.object_id, obj.category, source, source, sha,
                    reason=f"unsupported file type '{path.suffix}' (expected {', '.join(MESH_EXTENSIONS)})")
    try:
        mesh = load_mesh(path)
        validate(mesh, config)
    except RejectedMesh as err:
        return index_row(obj.object_id, obj.category, source, source, sha, reason=str(err))
    except Exception as err:  # noqa: BLE001 - any loader failure is this object's problem only
        return index_row(obj.object_id, obj.category, source, source, sha,
                    reason=f"unreadable: {type(err).__name__}: {str(err)[:200]}")
    return index_row(obj.object_id, obj.category, source, source, sha, mesh, normalising_transform(mesh))


def _build_procedural_object(task: tuple) -> dict:
    """(category, index, seed, out_dir, assembly mirror p, assembly lathe p, appearance weights) -> the object's
    GLB written and its index row."""
    category, i, seed, out_dir, mirror_p, lathe_p, appearance = task
    object_id = f"{category}_{i:04d}"
    mesh = procedural.make_object(category, seed, object_id, mirror_p, lathe_p, appearance)
    path = out_dir / category / f"{object_id}.glb"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, mesh.export(file_type="glb"))
    return index_row(object_id, category, f"procedural:{category}/{i}", path.as_posix(), sha256_file(path), mesh, np.eye(4))


def family_counts(config: MeshesConfig) -> dict[str, int]:
    """Objects of each extra (train-only) family: the assemblies and the object-like shape families."""
    return {"assembly": config.assemblies, **config.shape_families.as_dict()}


def build_procedural(config: MeshesConfig, out_dir: Path) -> list[dict]:
    """Generate the embedded set as GLB files under ``out_dir``; one index row per object."""
    # An empty list means every category and every extra family (the assemblies, the shape families);
    # a list names what to build, extra families among them.
    wanted = set(config.categories)
    unknown = sorted(wanted - set(procedural.CATEGORIES) - set(procedural.EXTRA_FAMILIES))
    if unknown:
        raise MeshSetError(f"meshes.categories: unknown procedural categories {', '.join(unknown)}; "
                           f"available: {', '.join(sorted({**procedural.CATEGORIES, **procedural.EXTRA_FAMILIES}))}")
    categories = sorted(wanted - set(procedural.EXTRA_FAMILIES)) if wanted else sorted(procedural.CATEGORIES)
    families = sorted(wanted & set(procedural.EXTRA_FAMILIES)) if wanted else sorted(procedural.EXTRA_FAMILIES)
    counts = family_counts(config)
    jobs = [(c, i) for c in categories for i in range(config.objects_per_category)]
    jobs += [(family, i) for family in families for i in range(counts[family])]
    tasks = [(category, i, config.seed, out_dir, config.assembly_mirror_p, config.assembly_lathe_p,
              procedural.appearance_for(category, config.appearance.as_dict(), config.appearance_categories))
             for category, i in jobs]
    workers = min(config.workers or os.cpu_count() or 1, max(1, len(tasks) // 8))  # a process pays its start-up
    progress = dict(total=len(tasks), desc="meshes", unit="obj", disable=None)
    if workers <= 1:
        rows = [_build_procedural_object(task) for task in tqdm(tasks, **progress)]
    else:  # each object depends only on (seed, its id): the same files in any process, in job order
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            rows = list(tqdm(pool.map(_build_procedural_object, tasks, chunksize=16), **progress))
        log.info("meshes: %d procedural objects built over %d processes", len(rows), workers)
    return rows


def discover(source: str) -> list[SourceObject]:
    path = Path(source)
    if not path.exists():
        raise MeshSetError(f"meshes.source: '{source}' does not exist (expected 'procedural', a folder "
                           f"ROOT/<category>/<object> or a CSV manifest object_id,category,path)")
    if path.is_dir():
        from pipeline.formats.views_release import looks_like_views_release

        if looks_like_views_release(path):
            raise MeshSetError(f"meshes.source: '{source}' looks like a Zero123 views_release root (uid folders "
                               f"of NNN.png + NNN.npy); set meshes.lvis_annotations to its LVIS annotation file "
                               f"and render.backend: views_release")
        return discover_folder(path)
    if path.suffix.lower() == ".csv":
        return discover_manifest(path)
    raise MeshSetError(f"meshes.source: '{source}' is neither a folder nor a .csv manifest")


def build_index(config: MeshesConfig, out_dir: Path, min_categories: int = 2) -> pa.Table:
    """Index the configured mesh set; raises MeshSetError when fewer than ``min_categories`` remain usable
    (a seen/unseen split needs 2; a set that is only scored, ``evaluate.mesh_sets``, 1)."""
    if config.lvis_annotations is not None:
        from pipeline.meshsets.objaverse import LvisError
        from pipeline.formats.views_release import ViewsReleaseError, index_rows

        try:
            rows = index_rows(config)
        except (LvisError, ViewsReleaseError) as err:
            raise MeshSetError(str(err)) from None
        if not rows:
            raise MeshSetError(f"meshes.source: '{config.source}' has no uid folder of the chosen LVIS categories")
    elif config.source == "procedural":
        rows = build_procedural(config, out_dir)
    else:
        objects = discover(config.source)
        if not objects:
            raise MeshSetError(f"meshes.source: '{config.source}' holds no objects")
        rows = [index_external(o, config) for o in tqdm(objects, desc="meshes", unit="obj", disable=None)]
    table = pa.Table.from_pylist(rows, schema=INDEX_SCHEMA)
    summarise(rows)
    usable = sorted({r["category"] for r in rows if r["status"] == "ok"})
    if len(usable) < min_categories:
        raise MeshSetError(f"meshes.source: '{config.source}' has {len(usable)} usable categories "
                           f"({', '.join(usable) or 'none'}); a seen/unseen split needs at least 2")
    return table


def summarise(rows: list[dict]) -> str:
    rejected = [r for r in rows if r["status"] != "ok"]
    reasons = Counter(r["reason"].split(":")[0] for r in rejected)
    line = f"{len(rejected)} of {len(rows)} objects rejected"
    if reasons:
        line += ": " + ", ".join(f"{n} {reason}" for reason, n in reasons.most_common())
    log.info(line)
    for r in rejected:
        log.info("rejected %s (%s): %s", r["object_id"], r["source_path"], r["reason"])
    return line
