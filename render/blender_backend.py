"""Blender backend: ``bpy`` (Workbench or Cycles) in a dedicated worker process.

``bpy`` holds about 540 MB, installs signal handlers and can segfault (Workbench without
EGL), so by default :class:`BlenderRenderer` runs it in a child process it owns and talks
to it through a pipe; a process that is itself a dedicated render worker can pass
``isolate=False`` and host ``bpy`` directly.

Per view Blender writes a multilayer OpenEXR (one part per pass, uncompressed: it only
lives in a private tmpfs folder) because ``bpy`` in background mode never fills the Viewer
node or the Render Result pixels, and :func:`read_exr` reads the float pixels back with
the Academy Software Foundation's ``OpenEXR`` bindings (any compression they support):
linear RGBA premultiplied by alpha (the object over black), alpha (transparent film: the
mask is alpha > 0.5) and the Z pass.
RGB is encoded to sRGB here, so no Blender PNG (with its per-run metadata stamps) is
ever stored; what leaves this module is pixels.

Camera: Blender cameras look down -Z with +Y up, so ``R_blender = diag(1, -1, -1) @ R_cv``
and the camera object's rotation (camera-to-world) is ``R_blender^T``. The lens is
``16 / tan(hfov/2)`` mm on a 32 mm horizontally fitted sensor (35 mm for 49.1 deg).

bpy 5.x notes: ``scene.node_tree`` is gone (compositing is ``scene.compositing_node_group``,
not used here), multilayer EXR is ``image_settings.media_type = 'MULTI_LAYER_IMAGE'``.
Each object's mesh, material and image datablocks are removed after its views, so a
long-lived process does not grow per object.
"""
from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import shutil
import tempfile
import time
import traceback
from collections import defaultdict
from typing import Sequence

import numpy as np
import OpenEXR

from render.base import MeshData, View, check_cameras, merge_parts, mesh_parts
from render.camera import Camera
from render.egl import require_egl
from render.lighting import Lighting

log = logging.getLogger(__name__)

CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0])
SENSOR_WIDTH_MM = 32.0
CLIP_START, CLIP_END = 0.05, 100.0


# --- pixels -------------------------------------------------------------------------------

EXR_MAGIC = b"\x76\x2f\x31\x01"


def read_exr(path: str) -> dict[str, np.ndarray]:
    """Every channel of every part of an OpenEXR file as (H, W) float32, through ``OpenEXR``.

    Keys are the full channel names (Blender: ``ViewLayer.Combined.R``, ``ViewLayer.Depth.Z``).
    Row 0 is the top of the image. Any compression the library reads is accepted. A file
    that is not OpenEXR, or whose pixels cannot all be read, raises ValueError naming it.
    """
    with open(path, "rb") as handle:
        if handle.read(4) != EXR_MAGIC:
            raise ValueError(f"{path}: not an OpenEXR file")
    try:
        # The headers first: on a damaged chunk the pixel read prints a warning and drops
        # the part (a truncated Depth part would go missing), so what it returns is checked.
        expected = [(part.name(), sorted(channel.name for channel in part.header["channels"]))
                    for part in OpenEXR.File(path, header_only=True).parts]
        # One thread: render workers are already one process per core.
        parts = OpenEXR.File(path, separate_channels=True, num_threads=1).parts
    except RuntimeError as error:
        raise ValueError(f"{path}: cannot read OpenEXR: {error}") from error
    found = [(part.name(), sorted(part.channels)) for part in parts]
    if found != expected:
        raise ValueError(f"{path}: OpenEXR pixels incomplete: read {found}, header lists {expected}")
    out: dict[str, np.ndarray] = {}
    for part in parts:
        for name, channel in part.channels.items():
            out[name] = np.asarray(channel.pixels).astype(np.float32, copy=False)
    return out


_SRGB_LUT_STEPS = 1 << 16
_SRGB_LUT = None


def _srgb_lut() -> np.ndarray:
    global _SRGB_LUT
    if _SRGB_LUT is None:
        x = np.arange(_SRGB_LUT_STEPS, dtype=np.float64) / (_SRGB_LUT_STEPS - 1)
        encoded = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)
        _SRGB_LUT = np.round(encoded * 255.0).astype(np.uint8)
    return _SRGB_LUT


def linear_to_srgb8(linear: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of linear values in [0, 1] to uint8 (Blender's 'Standard' view).

    Through a 65536-entry table: linear steps of 1.5e-5 move the result by at most 0.05 of
    a level, so it matches the exact formula up to rare ties at a rounding boundary.
    """
    index = np.clip(linear, 0.0, 1.0) * (_SRGB_LUT_STEPS - 1) + 0.5
    return _srgb_lut()[index.astype(np.uint16)]


@contextlib.contextmanager
def _silenced(fd: int):
    """Redirect an OS-level file descriptor to /dev/null (Blender prints 'Saved:' lines from C)."""
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


# --- Cycles devices -----------------------------------------------------------------------

GPU_KINDS = {"optix": "OPTIX", "cuda": "CUDA", "hip": "HIP"}  # render.blender.device -> Cycles' name
AUTO_ORDER = ("optix", "cuda", "hip")  # OptiX first: on NVIDIA cards it is the faster of the two


def choose_cycles_device(preferences, wanted: str) -> tuple[str, str]:
    """Pick Cycles' device: (``scene.cycles.device`` value, a description to log).

    ``preferences`` is the Cycles add-on's preferences (``compute_device_type``,
    ``refresh_devices()``, ``devices`` with ``name``, ``type``, ``use``). ``auto`` takes the
    first GPU kind of :data:`AUTO_ORDER` that Blender sees, else the CPU; a named GPU kind
    that Blender does not see raises RuntimeError saying what it does see.
    """
    if wanted == "cpu":
        return "CPU", "CPU (render.blender.device: cpu)"
    seen: dict[str, list[str]] = {}
    for name in (AUTO_ORDER if wanted == "auto" else (wanted,)):
        kind = GPU_KINDS[name]
        preferences.compute_device_type = kind
        preferences.refresh_devices()
        gpus = [d for d in preferences.devices if d.type == kind]
        seen[kind] = [d.name for d in gpus]
        if gpus:
            for device in preferences.devices:
                device.use = device.type == kind  # every GPU of that kind, not the CPU beside them
            return "GPU", f"{kind} ({', '.join(d.name for d in gpus)})"
    preferences.compute_device_type = "NONE"
    if wanted != "auto":
        raise RuntimeError(f"render.blender.device: {wanted!r} requested but Blender sees no {GPU_KINDS[wanted]} "
                           f"device (no driver, no GPU, or none visible to this process); use 'auto' or 'cpu'")
    return "CPU", "CPU (Blender sees no " + ", ".join(seen) + " device)"


# --- the bpy side -------------------------------------------------------------------------

class BpyScene:
    """A Blender scene in this process, set up once; :meth:`render` draws one object's views."""

    def __init__(self, config) -> None:
        self.config = config
        self.engine = config.blender.engine
        if self.engine == "workbench":
            require_egl("Blender Workbench")
        with _silenced(1), _silenced(2):  # EGL probing and factory-settings chatter
            import bpy
            self.bpy = bpy
            bpy.ops.wm.read_factory_settings(use_empty=True)
        self.tmpdir = tempfile.mkdtemp(prefix="sacpose-blender-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
        self.timings: dict[str, float] = defaultdict(float)
        self._first_render = True
        self.device = ""  # Cycles: which device traces rays (logged by the caller)
        scene = bpy.context.scene
        self.scene = scene
        size = config.image_size
        render = scene.render
        render.resolution_x = render.resolution_y = size
        render.resolution_percentage = 100
        render.pixel_aspect_x = render.pixel_aspect_y = 1.0
        render.film_transparent = True
        render.use_compositing = False
        render.use_sequencer = False
        render.use_stamp = False
        if config.blender.threads > 0:
            render.threads_mode = "FIXED"
            render.threads = config.blender.threads
        settings = render.image_settings
        settings.media_type = "MULTI_LAYER_IMAGE"
        settings.file_format = "OPEN_EXR_MULTILAYER"
        settings.exr_codec = "NONE"
        settings.color_depth = "32"
        render.filepath = os.path.join(self.tmpdir, "view.exr")
        scene.view_layers[0].use_pass_z = bool(config.save_depth)

        camera_data = bpy.data.cameras.new("camera")
        camera_data.sensor_fit = "HORIZONTAL"
        camera_data.sensor_width = SENSOR_WIDTH_MM
        camera_data.lens = (SENSOR_WIDTH_MM / 2.0) / np.tan(np.deg2rad(config.hfov_deg) / 2.0)
        camera_data.shift_x = camera_data.shift_y = 0.0
        camera_data.clip_start, camera_data.clip_end = CLIP_START, CLIP_END
        self.camera = bpy.data.objects.new("camera", camera_data)
        scene.collection.objects.link(self.camera)
        scene.camera = self.camera

        if self.engine == "workbench":
            render.engine = "BLENDER_WORKBENCH"
            scene.display.render_aa = "8" if config.antialias else "OFF"
            shading = scene.display.shading
            shading.light = "STUDIO"
            shading.use_world_space_lighting = True
            shading.show_shadows = False
            shading.show_cavity = False
            shading.show_object_outline = False
            shading.show_specular_highlight = False
        else:
            render.engine = "CYCLES"
            cycles = scene.cycles
            preferences = bpy.context.preferences.addons["cycles"].preferences
            with _silenced(2):  # Cycles warns on stderr for every GPU library it does not find
                cycles.device, self.device = choose_cycles_device(preferences, config.blender.device)
            cycles.samples = config.blender.samples
            cycles.use_adaptive_sampling = False
            cycles.use_denoising = bool(config.blender.denoise)
            cycles.seed = config.seed
            cycles.use_animated_seed = False
            cycles.max_bounces = config.blender.max_bounces
            cycles.pixel_filter_type = "BLACKMAN_HARRIS"
            world = bpy.data.worlds.new("world")
            scene.world = world
            self.background = world.node_tree.nodes["Background"]
            self.background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
            sun = bpy.data.lights.new("key", "SUN")
            sun.angle = np.deg2rad(5.0)
            self.sun = bpy.data.objects.new("key", sun)
            scene.collection.objects.link(self.sun)

    # one object

    def _add_object(self, data: MeshData):
        bpy = self.bpy
        mesh = bpy.data.meshes.new("object")
        n_vertices, n_faces = len(data.vertices), len(data.faces)
        mesh.vertices.add(n_vertices)
        mesh.vertices.foreach_set("co", data.vertices.reshape(-1))
        mesh.loops.add(3 * n_faces)
        mesh.loops.foreach_set("vertex_index", data.faces.reshape(-1))
        mesh.polygons.add(n_faces)
        mesh.polygons.foreach_set("loop_start", np.arange(0, 3 * n_faces, 3, dtype=np.int32))
        mesh.update()
        mesh.normals_split_custom_set_from_vertices(data.normals.astype(np.float64))
        created = {"mesh": mesh, "materials": [], "images": []}
        material = bpy.data.materials.new("object")
        created["materials"].append(material)
        nodes, links = material.node_tree.nodes, material.node_tree.links
        bsdf = nodes.get("Principled BSDF")
        bsdf.inputs["Roughness"].default_value = 0.8
        bsdf.inputs["Metallic"].default_value = 0.0
        shading = self.scene.display.shading
        if data.textured:
            uv_layer = mesh.uv_layers.new(name="UVMap")
            uv_layer.data.foreach_set("uv", data.uv[data.faces.reshape(-1)].reshape(-1))
            height, width, channels = data.texture.shape
            image = bpy.data.images.new("texture", width, height, alpha=channels == 4)
            rgba = np.ones((height, width, 4), np.float32)
            rgba[..., :channels] = data.texture.astype(np.float32) / 255.0
            image.pixels.foreach_set(np.flipud(rgba).reshape(-1))  # Blender rows run bottom to top
            image.pack()
            created["images"].append(image)
            texture = nodes.new("ShaderNodeTexImage")
            texture.image = image
            texture.interpolation = "Linear"
            nodes.active = texture
            links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
            shading.color_type = "TEXTURE"
        else:
            attribute = mesh.color_attributes.new("Col", "FLOAT_COLOR", "POINT")
            attribute.data.foreach_set("color", (data.vertex_colors.astype(np.float32) / 255.0).reshape(-1))
            mesh.color_attributes.active_color = attribute
            colour = nodes.new("ShaderNodeVertexColor")
            colour.layer_name = "Col"
            links.new(colour.outputs["Color"], bsdf.inputs["Base Color"])
            shading.color_type = "VERTEX"
        mesh.materials.append(material)
        obj = bpy.data.objects.new("object", mesh)
        self.scene.collection.objects.link(obj)
        created["object"] = obj
        return created

    def _remove_object(self, created) -> None:
        bpy = self.bpy
        bpy.data.objects.remove(created["object"], do_unlink=True)
        bpy.data.meshes.remove(created["mesh"], do_unlink=True)
        for material in created["materials"]:
            bpy.data.materials.remove(material, do_unlink=True)
        for image in created["images"]:
            bpy.data.images.remove(image, do_unlink=True)

    def _set_lighting(self, lighting: Lighting) -> None:
        from mathutils import Matrix

        if self.engine == "workbench":
            # Studio lights are not scene lights: turn the studio rig to the key light's azimuth.
            angle = (lighting.azimuth_rad + np.pi) % (2 * np.pi) - np.pi
            self.scene.display.shading.studiolight_rotate_z = angle
            return
        self.sun.data.energy = lighting.intensity
        self.background.inputs["Strength"].default_value = lighting.ambient
        z = -np.asarray(lighting.direction, dtype=np.float64)  # the sun shines along its local -Z
        helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        pose = np.eye(4)
        pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        self.sun.matrix_world = Matrix(pose.tolist())

    def _set_camera(self, camera: Camera) -> None:
        from mathutils import Matrix

        pose = np.eye(4)
        pose[:3, :3] = (CV_TO_BLENDER @ camera.R).T  # camera-to-world of Blender's camera axes
        pose[:3, 3] = camera.position
        self.camera.matrix_world = Matrix(pose.tolist())

    def render(self, data: MeshData, cameras: Sequence[Camera], lighting: Lighting) -> list[View]:
        start = time.perf_counter()
        created = self._add_object(data)
        self._set_lighting(lighting)
        self.timings["build"] += time.perf_counter() - start
        views = []
        try:
            for camera in cameras:
                self._set_camera(camera)
                start = time.perf_counter()
                with _silenced(1), (_silenced(2) if self._first_render else contextlib.nullcontext()):
                    self.bpy.ops.render.render(write_still=True)  # the first one probes EGL noisily
                self._first_render = False
                middle = time.perf_counter()
                channels = read_exr(self.scene.render.filepath)
                done = time.perf_counter()
                self.timings["draw"] += middle - start
                self.timings["readback"] += done - middle
                views.append(self._view(channels))
                self.timings["post"] += time.perf_counter() - done
        finally:
            self._remove_object(created)
        return views

    def _view(self, channels: dict[str, np.ndarray]) -> View:
        prefix = "ViewLayer.Combined."
        rgb = np.stack([channels[prefix + c] for c in "RGB"], axis=-1)
        alpha = channels[prefix + "A"]
        mask = alpha > 0.5
        depth = None
        if self.config.save_depth:
            z = channels["ViewLayer.Depth.Z"]
            depth = np.where(mask & (z < CLIP_END), z, 0.0).astype(np.float32)
        return View(rgb=linear_to_srgb8(rgb), mask=mask, depth=depth)

    def datablock_counts(self) -> dict[str, int]:
        """How many datablocks of each per-object kind exist (constant across objects: no leak)."""
        data = self.bpy.data
        return {"objects": len(data.objects), "meshes": len(data.meshes), "materials": len(data.materials),
                "images": len(data.images)}

    def close(self) -> None:
        shutil.rmtree(self.tmpdir, ignore_errors=True)


# --- the caller side ----------------------------------------------------------------------

def _serve(conn, config) -> None:
    """Child process loop: build the scene, then answer render requests until told to stop."""
    try:
        scene = BpyScene(config)
    except BaseException as err:  # noqa: BLE001 - report any start-up failure to the parent
        conn.send(("error", f"{type(err).__name__}: {err}", traceback.format_exc()))
        return
    conn.send(("ready", scene.device, None))
    try:
        while True:
            message = conn.recv()
            if message[0] == "stop":
                break
            if message[0] == "stats":
                conn.send(("stats", scene.datablock_counts(), None))
                continue
            _, data, cameras, lighting = message
            try:
                views = scene.render(data, cameras, lighting)
                conn.send(("views", views, dict(scene.timings)))
            except Exception as err:  # noqa: BLE001 - one object's failure, not the process's
                conn.send(("error", f"{type(err).__name__}: {err}", traceback.format_exc()))
    except EOFError:
        pass
    finally:
        scene.close()


class BlenderRenderer:
    """Renders views with Blender; reuse the instance for every object.

    ``isolate=True`` (default) runs bpy in a child process owned by this object; a crash
    there raises RuntimeError here instead of killing the caller.
    """

    def __init__(self, config, isolate: bool = True) -> None:
        self.config = config
        self.image_size = config.image_size
        self.isolate = isolate
        self.timings: dict[str, float] = defaultdict(float)
        if config.blender.engine == "workbench":
            require_egl("Blender Workbench")  # before any process could segfault on it
        self.device = ""
        if not isolate:
            self._scene = BpyScene(config)
            self.timings = self._scene.timings
            self.device = self._scene.device
            return
        context = mp.get_context("spawn")
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, config), daemon=True,
                                        name="blender-render")
        self._process.start()
        child.close()
        kind, message, trace = self._receive("starting Blender")
        if kind == "error":
            self.close()
            raise RuntimeError(f"Blender worker failed to start: {message}\n{trace}")
        self.device = message
        if self.device:
            log.info("Cycles device: %s", self.device)

    def _receive(self, what: str):
        try:
            return self._conn.recv()
        except (EOFError, ConnectionError):
            self._process.join(timeout=5)
            code = self._process.exitcode
            raise RuntimeError(f"Blender worker process died while {what} (exit code {code}"
                               f"{', a crash signal' if code is not None and code < 0 else ''})") from None

    def render(self, mesh, cameras: Sequence[Camera], lighting: Lighting) -> list[View]:
        """One :class:`View` per camera of ``mesh`` (one mesh, or a list of parts) under ``lighting``.

        Blender draws one material per object: several parts are merged, a textured part taking its
        texture's mean colour (pyrender draws each part with its own material)."""
        check_cameras(cameras, self.image_size)
        data = merge_parts(mesh_parts(mesh))
        if not self.isolate:
            return self._scene.render(data, cameras, lighting)
        self._conn.send(("render", data, list(cameras), lighting))
        kind, payload, extra = self._receive("rendering")
        if kind == "error":
            raise RuntimeError(f"Blender failed to render: {payload}\n{extra}")
        self.timings.clear()
        self.timings.update(extra)
        return payload

    def datablock_counts(self) -> dict[str, int]:
        if not self.isolate:
            return self._scene.datablock_counts()
        self._conn.send(("stats", None, None, None))
        return self._receive("counting datablocks")[1]

    def close(self) -> None:
        if not self.isolate:
            if getattr(self, "_scene", None) is not None:
                self._scene.close()
                self._scene = None
            return
        process = getattr(self, "_process", None)
        if process is None:
            return
        try:
            if process.is_alive():
                self._conn.send(("stop", None, None, None))
        except (BrokenPipeError, OSError):
            pass
        process.join(timeout=10)
        if process.is_alive():
            process.kill()
            process.join()
        self._conn.close()
        self._process = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
