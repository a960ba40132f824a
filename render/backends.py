"""Choosing a backend by name: the one module that knows every backend (each imports ``render.base``)."""
from __future__ import annotations

import importlib.util

from render.base import Renderer
from render.egl import RendererUnavailable


def make_renderer(config, **kwargs) -> Renderer:
    """The backend named by ``config.backend`` (a :class:`~render.config.RenderConfig`)."""
    if config.backend == "pyrender":
        from render.pyrender_backend import PyrenderRenderer
        return PyrenderRenderer(config, **kwargs)
    if config.backend == "blender":
        missing = [name for name in ("bpy", "OpenEXR") if importlib.util.find_spec(name) is None]
        if missing:
            raise RendererUnavailable(f"render.backend: blender needs {' and '.join(missing)}, which the "
                                      "'blender' extra installs: pip install -c constraints.txt -e '.[blender]' "
                                      "(make setup installs it with the dev extra)")
        from render.blender_backend import BlenderRenderer
        return BlenderRenderer(config, **kwargs)
    raise ValueError(f"render.backend: {config.backend!r} is not one of pyrender, blender")
