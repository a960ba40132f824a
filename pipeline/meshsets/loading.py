"""Loading a mesh file or an object folder as it is: its parts with their own materials, validated
and normalised (bounding-box centre at the origin, longest side 1)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import trimesh

log = logging.getLogger(__name__)


MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")


class MeshSetError(ValueError):
    """A mesh set that cannot be indexed at all (as opposed to one bad object)."""


class RejectedMesh(ValueError):
    """One object that cannot be used; the message is the reason stored in the index."""


def mesh_files(folder: Path) -> list[Path]:
    """Every mesh file under ``folder`` (an object shipped as parts), sorted by relative path."""
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS)


def load_parts(path: Path) -> list[trimesh.Trimesh]:
    """The triangle-mesh parts of a file (a scene's geometries with their transforms applied), or of
    every mesh file of a folder, each with its own material: flattening them into one mesh would
    re-pack their textures into one atlas, which scrambles tiled texture coordinates."""
    files = mesh_files(path) if path.is_dir() else [path]
    if not files:
        raise RejectedMesh("folder holds no mesh file")
    parts = []
    for file in files:
        loaded = trimesh.load(str(file), process=False)
        if isinstance(loaded, trimesh.Scene):
            if not loaded.geometry:
                raise RejectedMesh(f"{file.name}: empty scene")
            loaded = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
            if not loaded:
                raise RejectedMesh(f"{file.name}: point cloud or curves, no faces")
        elif isinstance(loaded, trimesh.PointCloud):
            raise RejectedMesh(f"{file.name}: point cloud, no faces")
        elif not isinstance(loaded, trimesh.Trimesh):
            raise RejectedMesh(f"{file.name}: not a triangle mesh ({type(loaded).__name__})")
        parts += loaded if isinstance(loaded, list) else [loaded]
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise RejectedMesh("empty mesh (no faces)")
    return parts


def load_mesh(path: Path) -> trimesh.Trimesh:
    """Load a file (or a folder of part files) as one mesh: its geometry, for validation and
    normalisation. What the renderer draws is :func:`load_normalized_parts`."""
    parts = load_parts(path)
    if len(parts) == 1:
        return parts[0]
    return trimesh.Trimesh(np.concatenate([p.vertices for p in parts]),
                           np.concatenate([p.faces + offset for p, offset in
                                           zip(parts, np.cumsum([0] + [len(p.vertices) for p in parts[:-1]]))]),
                           process=False)


def normalising_transform(mesh: trimesh.Trimesh) -> np.ndarray:
    """4x4 that moves the bounding-box centre to the origin and scales the longest side to 1."""
    used = mesh.vertices[np.unique(mesh.faces)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    scale = 1.0 / float(np.max(hi - lo))
    transform = np.eye(4)
    transform[:3, :3] *= scale
    transform[:3, 3] = -scale * (lo + hi) / 2
    return transform


def _normalise(mesh: trimesh.Trimesh, transform) -> trimesh.Trimesh:
    if transform is not None:
        matrix = np.asarray(transform, dtype=np.float64).reshape(4, 4)
        if not np.allclose(matrix, np.eye(4)):
            mesh.apply_transform(matrix)
    return mesh


def load_normalized_mesh(mesh_path: str | Path, transform=None) -> trimesh.Trimesh:
    """The geometry of one index row as one mesh, normalised (surface points, exports)."""
    return _normalise(load_mesh(Path(mesh_path)), transform)


def load_normalized_parts(mesh_path: str | Path, transform=None) -> list[trimesh.Trimesh]:
    """The parts of one index row, normalised, each with its own material: what the render stage draws."""
    return [_normalise(part, transform) for part in load_parts(Path(mesh_path))]
