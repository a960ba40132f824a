"""What every backend takes and returns, independent of the renderer.

A backend receives a normalised ``trimesh.Trimesh`` (centred, longest side 1) with vertex
colours or a texture, a list of :class:`~render.camera.Camera` and one
:class:`~render.lighting.Lighting`, and returns one :class:`View` per camera. The mesh is
first reduced to plain arrays (:class:`MeshData`), the same for both backends, so they
draw the same triangles with the same normals and colours.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, Sequence, Union

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from render.camera import Camera
from render.lighting import Lighting

# Edges sharper than this are shaded flat (vertices split), smoother ones smooth.
SMOOTH_ANGLE_DEG = 30.0
DEFAULT_COLOUR = np.array([180, 180, 180, 255], dtype=np.uint8)


@dataclass
class View:
    """One rendered view. ``rgb`` (H, W, 3) uint8 over black, ``mask`` (H, W) bool,
    ``depth`` (H, W) float32 camera-frame z in world units (0 = background) or None."""

    rgb: np.ndarray
    mask: np.ndarray
    depth: Optional[np.ndarray] = None


@dataclass
class MeshData:
    """A triangle mesh as plain arrays: what a backend draws.

    vertices (N, 3) float32, faces (F, 3) int32, normals (N, 3) float32; colours are
    either ``vertex_colors`` (N, 4) uint8 (glTF COLOR_0 semantics: linear) or ``uv``
    (N, 2) float32 with ``texture`` (H, W, 3|4) uint8 (rows top to bottom, v = 0 at the
    image's bottom row, as in OBJ/glTF-via-trimesh).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    vertex_colors: Optional[np.ndarray] = None
    uv: Optional[np.ndarray] = None
    texture: Optional[np.ndarray] = None

    @property
    def textured(self) -> bool:
        return self.uv is not None and self.texture is not None


def _texture_image(visual) -> np.ndarray | None:
    material = getattr(visual, "material", None)
    if material is None:
        return None
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    if image is None:
        return None
    array = np.asarray(image.convert("RGBA") if hasattr(image, "convert") else image)
    return np.ascontiguousarray(array.astype(np.uint8))


def _material_colour(visual) -> np.ndarray:
    """The flat RGBA colour of a material without a usable texture (grey when none)."""
    material = getattr(visual, "material", None)
    for name in ("baseColorFactor", "main_color"):
        colour = getattr(material, name, None) if material is not None else None
        if colour is None:
            continue
        colour = np.asarray(colour, dtype=np.float64).reshape(-1)
        if colour.size < 3:
            continue
        if colour.max() <= 1.0:  # float factors in [0, 1]
            colour = colour * 255.0
        rgba = np.full(4, 255.0)
        rgba[: min(4, colour.size)] = colour[:4]
        return np.clip(np.round(rgba), 0, 255).astype(np.uint8)
    return DEFAULT_COLOUR


def crease_split(mesh: trimesh.Trimesh, angle_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split vertices along edges sharper than ``angle_deg``; smooth normals elsewhere.

    Two face corners at the same vertex stay one vertex when their faces are joined by a
    chain of edges at that vertex whose dihedral angles are below the threshold. Returns
    ``source`` (M,) the original vertex of each new vertex, ``faces`` (F, 3) into the new
    vertices and ``normals`` (M, 3), area-weighted means of the faces around each.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n_corners = 3 * len(faces)
    adjacency = mesh.face_adjacency  # (A, 2) faces sharing an edge
    smooth = mesh.face_adjacency_angles < np.deg2rad(angle_deg)
    pairs, edges = adjacency[smooth], mesh.face_adjacency_edges[smooth]  # (S, 2), (S, 2) shared vertex ids
    links = []
    for end in range(2):  # join the two faces' corners at each end of the shared edge
        vertex = edges[:, end]
        corner_a = 3 * pairs[:, 0] + np.argmax(faces[pairs[:, 0]] == vertex[:, None], axis=1)
        corner_b = 3 * pairs[:, 1] + np.argmax(faces[pairs[:, 1]] == vertex[:, None], axis=1)
        links.append(np.stack([corner_a, corner_b], axis=1))
    links = np.concatenate(links) if links else np.zeros((0, 2), np.int64)
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(n_corners, n_corners))
    _, labels = connected_components(graph, directed=False)
    # Corners of different original vertices never share a label (links join equal vertices only).
    # Renumber labels by first corner so the output order is a pure function of the input.
    _, first, new_index = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    new_index = rank[new_index.reshape(-1)]
    source = faces.reshape(-1)[first[order]]
    weighted = np.cross(*(mesh.vertices[faces[:, 1:]] - mesh.vertices[faces[:, :1]]).transpose(1, 0, 2))  # (F, 3)
    normals = np.zeros((len(source), 3))
    np.add.at(normals, new_index, np.repeat(weighted, 3, axis=0))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-300), np.array([0.0, 0.0, 1.0]))
    return source, new_index.reshape(-1, 3), normals


def mesh_data(mesh: trimesh.Trimesh, smooth_angle_deg: float = SMOOTH_ANGLE_DEG) -> MeshData:
    """Arrays of ``mesh`` with normals smooth within ``smooth_angle_deg`` and split beyond it."""
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"mesh_data: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError("mesh_data: mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh_data: mesh has NaN or infinite vertices")
    source, faces, normals = crease_split(mesh, smooth_angle_deg)
    vertices = np.ascontiguousarray(mesh.vertices[source], dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    visual = mesh.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None:
        texture = _texture_image(visual)
        if texture is not None:
            uv = np.ascontiguousarray(np.asarray(visual.uv)[source], dtype=np.float32)
            return MeshData(vertices, faces, normals, uv=uv, texture=texture)
        colours = np.tile(_material_colour(visual), (len(vertices), 1))
    elif visual.kind in ("vertex", "face"):
        colours = np.asarray(visual.vertex_colors, dtype=np.uint8)[source]
    else:
        colours = np.tile(_material_colour(visual), (len(vertices), 1))
    return MeshData(vertices, faces, normals, vertex_colors=np.ascontiguousarray(colours[:, :4]))


# What a backend draws: one mesh, or an object's parts, each with its own material.
Mesh = Union[trimesh.Trimesh, MeshData, Sequence[Union[trimesh.Trimesh, MeshData]]]


def mesh_parts(mesh: Mesh) -> list[MeshData]:
    """The arrays of every part of ``mesh`` (one mesh is one part)."""
    parts = [mesh] if isinstance(mesh, (trimesh.Trimesh, MeshData)) else list(mesh)
    if not parts:
        raise ValueError("mesh_parts: no parts given")
    return [part if isinstance(part, MeshData) else mesh_data(part) for part in parts]


def merge_parts(parts: Sequence[MeshData]) -> MeshData:
    """One vertex-coloured mesh of several parts (a textured part takes its texture's mean colour):
    for a backend that draws one material per object."""
    if len(parts) == 1:
        return parts[0]
    colours = []
    for part in parts:
        if part.textured:
            mean = part.texture[..., :3].reshape(-1, 3).mean(axis=0)
            colours.append(np.tile(np.r_[np.round(mean), 255].astype(np.uint8), (len(part.vertices), 1)))
        else:
            colours.append(part.vertex_colors)
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return MeshData(np.concatenate([p.vertices for p in parts]),
                    np.concatenate([p.faces + o for p, o in zip(parts, offsets)]).astype(np.int32),
                    np.concatenate([p.normals for p in parts]), vertex_colors=np.concatenate(colours))


class Renderer(Protocol):
    """A backend: holds its renderer (GL context, Blender process) across objects."""

    def render(self, mesh: Mesh, cameras: Sequence[Camera], lighting: Lighting) -> list[View]:
        ...

    def close(self) -> None:
        ...


def check_cameras(cameras: Sequence[Camera], image_size: int) -> None:
    if not cameras:
        raise ValueError("render: no cameras given")
    for camera in cameras:
        if camera.image_size != image_size:
            raise ValueError(f"render: camera image_size {camera.image_size} != renderer image_size {image_size}")
