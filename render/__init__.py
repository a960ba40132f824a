"""Rendering library: views with masks and exact OpenCV camera rotations, by pyrender or Blender.

    from render import RenderConfig, sample_cameras, sample_lighting, make_renderer
    cameras = sample_cameras(rng, 12, image_size=256)
    with make_renderer(RenderConfig()) as renderer:
        views = renderer.render(mesh, cameras, sample_lighting(rng))

Imports no other package of this repository (``sacpose``, ``pipeline``). Names are re-exported
lazily (PEP 562), so ``import render.config`` (the params loader, in every stage) neither
loads a backend nor makes a stage depend on one.
"""
from importlib import import_module

_EXPORTS = {
    **{name: "base" for name in ("MeshData", "Renderer", "View", "mesh_data")},
    "make_renderer": "backends",
    **{name: "camera" for name in ("Camera", "inplane_rotation", "intrinsics", "look_at", "make_camera",
                                   "project_points", "rot_z", "sample_cameras", "sample_directions")},
    "BlenderConfig": "config", "RenderConfig": "config",
    "contact_sheet": "contact_sheet",
    **{name: "egl" for name in ("RendererUnavailable", "egl_problem", "require_egl")},
    **{name: "lighting" for name in ("DEFAULT_LIGHTING", "Lighting", "sample_lighting")},
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'render' has no attribute {name!r}")
    return getattr(import_module(f".{_EXPORTS[name]}", __name__), name)
