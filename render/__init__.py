"""Rendering library: views with masks and exact OpenCV camera rotations, by pyrender or Blender.

    from render import RenderConfig, sample_cameras, sample_lighting, make_renderer
    cameras = sample_cameras(rng, 12, image_size=256)
    with make_renderer(RenderConfig()) as renderer:
        views = renderer.render(mesh, cameras, sample_lighting(rng))

Imports no other package of this repository (``sacpose``, ``pipeline``).
"""
from render.base import MeshData, Renderer, View, make_renderer, mesh_data
from render.camera import (Camera, inplane_rotation, intrinsics, look_at, make_camera, project_points, rot_z,
                           sample_cameras, sample_directions)
from render.config import BlenderConfig, RenderConfig
from render.contact_sheet import contact_sheet
from render.egl import RendererUnavailable, egl_problem, require_egl
from render.lighting import DEFAULT_LIGHTING, Lighting, sample_lighting

__all__ = [
    "BlenderConfig", "Camera", "DEFAULT_LIGHTING", "contact_sheet", "Lighting", "MeshData", "RenderConfig", "Renderer",
    "RendererUnavailable", "View", "egl_problem", "inplane_rotation", "intrinsics", "look_at", "make_camera",
    "make_renderer", "mesh_data", "project_points", "require_egl", "rot_z", "sample_cameras",
    "sample_directions", "sample_lighting",
]
