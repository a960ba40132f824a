"""pyrender backend: offscreen OpenGL through EGL (OSMesa as a fallback).

One :class:`PyrenderRenderer` owns one GL context and one ``pyrender.Scene`` for the life
of the process; per object only the mesh node is swapped, per view only the camera pose
moves. The mask is where the depth buffer holds geometry (depth > 0), never a colour
threshold, so black parts of an object are still masked.

pyrender's camera looks down -z with +y up (OpenGL); our cameras are OpenCV. With
``R_gl = diag(1, -1, -1) @ R_cv`` the pyrender camera pose (camera-to-world) is
``[[R_gl^T, C], [0, 1]]``.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from collections import defaultdict
from typing import Sequence

import numpy as np

from render.base import Mesh, MeshData, View, check_cameras, mesh_parts
from render.camera import Camera
from render.egl import OSMESA_HINT, EGL_HINT, RendererUnavailable, egl_problem, osmesa_problem
from render.lighting import Lighting

log = logging.getLogger(__name__)

CV_TO_GL = np.diag([1.0, -1.0, -1.0])
Z_NEAR, Z_FAR = 0.05, 100.0


def select_platform() -> str:
    """Choose PyOpenGL's platform before OpenGL is imported: EGL, else OSMesa with a warning.

    An explicit ``PYOPENGL_PLATFORM`` other than egl/osmesa is respected as is.
    """
    requested = os.environ.get("PYOPENGL_PLATFORM", "")
    if requested not in ("", "egl", "osmesa"):
        return requested
    if requested == "osmesa":
        problem = osmesa_problem()
        if problem:
            raise RendererUnavailable(f"pyrender: PYOPENGL_PLATFORM=osmesa but {problem}. {OSMESA_HINT}.")
        return "osmesa"
    egl = egl_problem()
    if egl is None:
        platform = "egl"
    else:
        if "OpenGL" in sys.modules and requested == "egl":
            raise RendererUnavailable(f"pyrender: {egl}, and OpenGL was already imported for EGL, so the "
                                      f"OSMesa fallback is not possible in this process. {EGL_HINT}.")
        osmesa = osmesa_problem()
        if osmesa is not None:
            raise RendererUnavailable(f"pyrender needs offscreen OpenGL: {egl} and {osmesa}. {EGL_HINT}; "
                                      f"or {OSMESA_HINT}.")
        log.warning("pyrender: EGL unavailable (%s); falling back to OSMesa (software, slower). %s.",
                    egl, EGL_HINT)
        platform = "osmesa"
    os.environ["PYOPENGL_PLATFORM"] = platform
    return platform


def camera_pose_gl(camera: Camera) -> np.ndarray:
    """pyrender (OpenGL) camera-to-world pose (4, 4) of an OpenCV camera."""
    pose = np.eye(4)
    pose[:3, :3] = (CV_TO_GL @ camera.R).T
    pose[:3, 3] = camera.position
    return pose


def light_pose(direction: np.ndarray) -> np.ndarray:
    """Pose (4, 4) of a directional light shining along ``direction`` (its local -z)."""
    z = -np.asarray(direction, dtype=np.float64)
    z /= np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return pose


class PyrenderRenderer:
    """Renders views of one object at a time; reuse the instance for every object."""

    def __init__(self, config) -> None:
        self.platform = select_platform()
        import pyrender  # after the platform is chosen

        self._pyrender = pyrender
        self.image_size = config.image_size
        self.save_depth = config.save_depth
        self.timings: dict[str, float] = defaultdict(float)  # seconds: build, draw, readback, post
        try:
            self._offscreen = pyrender.OffscreenRenderer(self.image_size, self.image_size)
        except Exception as err:  # noqa: BLE001 - context creation failures have many types
            raise RendererUnavailable(f"pyrender could not create an offscreen {self.platform} context: "
                                      f"{type(err).__name__}: {err}. {EGL_HINT}.") from err
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._camera_node = self._scene.add(pyrender.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=Z_NEAR, zfar=Z_FAR))
        self._light_node = self._scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=1.0))
        self._mesh_node = None
        self._fill_nodes = []
        if not config.antialias:
            self._disable_multisampling()
        self._instrument_readback()

    def _disable_multisampling(self) -> None:
        """Give pyrender's main framebuffer single-sample storage (it hard-codes 4x MSAA).

        On llvmpipe a multisampled framebuffer of any sample count costs about 2.5x the
        single-sample one and dominates the time per view (bench/render.py).
        """
        import pyrender.renderer as module

        renderer = self._offscreen._renderer
        inner = renderer._configure_main_framebuffer

        def configure_single_sample():
            multisample = module.glRenderbufferStorageMultisample
            module.glRenderbufferStorageMultisample = lambda target, samples, *args: multisample(target, 0, *args)
            try:
                inner()
            finally:
                module.glRenderbufferStorageMultisample = multisample

        renderer._configure_main_framebuffer = configure_single_sample

    def _instrument_readback(self) -> None:
        """Time read-back separately from drawing (glFinish first, so draw time is not counted)."""
        from OpenGL.GL import glFinish

        inner = self._offscreen._renderer._read_main_framebuffer

        def timed_read(scene, flags):
            glFinish()
            start = time.perf_counter()
            try:
                return inner(scene, flags)
            finally:
                self.timings["readback"] += time.perf_counter() - start

        self._offscreen._renderer._read_main_framebuffer = timed_read

    def _build_mesh(self, parts: Sequence[MeshData], lighting: Lighting):
        """One pyrender mesh of one primitive per part, each with its own material (texture or colours)."""
        return self._pyrender.Mesh(primitives=[self._primitive(data, lighting) for data in parts])

    def _primitive(self, data: MeshData, lighting: Lighting):
        pyrender = self._pyrender
        surface = dict(metallicFactor=lighting.metallic, roughnessFactor=lighting.roughness, alphaMode="OPAQUE")
        if data.textured:
            channels = "RGBA" if data.texture.shape[2] == 4 else "RGB"
            texture = pyrender.Texture(source=data.texture, source_channels=channels)
            material = pyrender.MetallicRoughnessMaterial(baseColorTexture=texture, **surface)
            primitive = pyrender.Primitive(positions=data.vertices, normals=data.normals, texcoord_0=data.uv,
                                           indices=data.faces, material=material)
        else:
            material = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], **surface)
            primitive = pyrender.Primitive(positions=data.vertices, normals=data.normals,
                                           color_0=data.vertex_colors.astype(np.float32) / 255.0,
                                           indices=data.faces, material=material)
        return primitive

    def render(self, mesh: Mesh, cameras: Sequence[Camera], lighting: Lighting) -> list[View]:
        """One :class:`View` per camera of ``mesh`` (one mesh, or a list of parts) under ``lighting``."""
        check_cameras(cameras, self.image_size)
        start = time.perf_counter()
        parts = mesh_parts(mesh)
        if self._mesh_node is not None:
            self._scene.remove_node(self._mesh_node)
            self._mesh_node = None
        self._mesh_node = self._scene.add(self._build_mesh(parts, lighting))
        self._scene.ambient_light = np.full(3, lighting.ambient)
        light = self._light_node.light
        light.intensity = lighting.intensity
        self._scene.set_pose(self._light_node, light_pose(lighting.direction))
        for node in self._fill_nodes:
            self._scene.remove_node(node)
        self._fill_nodes = [self._scene.add(self._pyrender.DirectionalLight(color=np.ones(3), intensity=strength),
                                            pose=light_pose(direction)) for direction, strength in lighting.fills]
        self.timings["build"] += time.perf_counter() - start

        views = []
        for camera in cameras:
            K = camera.K
            cam = self._camera_node.camera
            cam.fx, cam.fy, cam.cx, cam.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            self._scene.set_pose(self._camera_node, camera_pose_gl(camera))
            start = time.perf_counter()
            read_before = self.timings["readback"]
            colour, depth = self._offscreen.render(self._scene)
            self.timings["draw"] += time.perf_counter() - start - (self.timings["readback"] - read_before)
            start = time.perf_counter()
            mask = depth > 0.0
            views.append(View(rgb=np.ascontiguousarray(colour[..., :3]), mask=mask,
                              depth=depth.astype(np.float32, copy=True) if self.save_depth else None))
            self.timings["post"] += time.perf_counter() - start
        return views

    def close(self) -> None:
        if getattr(self, "_offscreen", None) is not None:
            self._offscreen.delete()
            self._offscreen = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
