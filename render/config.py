"""Typed settings of the renderer (the ``render:`` section of ``params.yaml``).

Defaults follow the benchmark protocol (``docs/protocol.md``): 12 views per
object, camera direction uniform on the sphere, radius U[1.5, 2.2], looking at the
origin, horizontal FoV 49.1 deg, square images. Angles are in degrees.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional


def _check_range(key: str, value: tuple[float, float] | None, lo: float | None = None,
                 hi: float | None = None) -> None:
    if value is None:
        return
    if len(value) != 2 or value[0] > value[1]:
        raise ValueError(f"{key}: {list(value)!r} must be [low, high] with low <= high")
    if lo is not None and value[0] < lo:
        raise ValueError(f"{key}: {list(value)!r} goes below the minimum {lo}")
    if hi is not None and value[1] > hi:
        raise ValueError(f"{key}: {list(value)!r} goes above the maximum {hi}")


@dataclass(frozen=True)
class BlenderConfig:
    """Settings used only by ``backend: blender``."""

    # workbench: Blender's fast rasteriser (studio lighting, needs EGL);
    # cycles: path tracing (scene lights, physically based) on `device`, slow on a CPU.
    engine: Literal["workbench", "cycles"] = "workbench"
    samples: int = field(default=16, metadata={"min": 1, "max": 4096, "help": "Cycles samples per pixel"})
    denoise: bool = field(default=False, metadata={"help": "Cycles OpenImageDenoise"})
    max_bounces: int = field(default=4, metadata={"min": 0, "max": 128, "help": "Cycles light bounces"})
    # Threads of one Blender process; 0 = Blender's choice (all cores). The render stage
    # sets 1 per worker when it runs several workers.
    threads: int = field(default=0, metadata={"min": 0, "max": 1024})
    # Where Cycles traces rays. auto: the first GPU kind Blender sees (OptiX, then CUDA, then
    # HIP), else the CPU; a named GPU kind that Blender does not see is an error.
    device: Literal["auto", "cpu", "cuda", "optix", "hip"] = "auto"


@dataclass(frozen=True)
class RenderConfig:
    """How every object of the mesh index becomes views (RGB, mask, R, K)."""

    # views_release: no rendering; the pipeline imports Zero123's renders (pipeline.formats.views_release)
    # with the render stage's pool, and only hfov_deg and png_compression apply.
    backend: Literal["pyrender", "blender", "views_release"] = "pyrender"
    image_size: int = field(default=128, metadata={"min": 16, "max": 4096, "help": "square image side, px"})
    views_per_object: int = field(default=12, metadata={"min": 1, "max": 10_000})
    radius_range: tuple[float, float] = field(default=(1.5, 2.2), metadata={"min": 0.5, "max": 100.0})
    hfov_deg: float = field(default=49.1, metadata={"min": 5.0, "max": 150.0})
    # Camera elevation above the world xy plane; None = the whole sphere.
    elevation_range_deg: Optional[tuple[float, float]] = field(default=None, metadata={"min": -90.0, "max": 90.0})
    # In-plane roll about the optical axis (counter-clockwise on screen); None = no roll.
    roll_range_deg: Optional[tuple[float, float]] = field(default=None, metadata={"min": -180.0, "max": 180.0})
    # Lighting, drawn once per object: one directional key light from a direction uniform
    # on the upper hemisphere above `light_elevation_range_deg`, plus ambient light.
    light_intensity_range: tuple[float, float] = field(default=(2.0, 4.0), metadata={"min": 0.0, "max": 100.0})
    light_elevation_range_deg: tuple[float, float] = field(default=(10.0, 90.0), metadata={"min": -90.0, "max": 90.0})
    ambient_range: tuple[float, float] = field(default=(0.3, 0.6), metadata={"min": 0.0, "max": 10.0})
    # Up to this many dimmer fill lights per object (0 to N, drawn), from anywhere, at 0.2 to 0.6 of the key.
    fill_lights: int = field(default=0, metadata={"min": 0, "max": 4})
    # Share of objects drawn glossy (roughness 0.15 to 0.5) and, half of those, metallic (0.5 to 0.9);
    # the rest matte (roughness 0.8, not metallic). pyrender only: Blender keeps its materials.
    gloss_p: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0})
    # Anti-aliased edges: pyrender 4x MSAA, Workbench 8 samples (Cycles always filters).
    # Off, each pixel is its centre's sample, so RGB edges match the mask exactly, and
    # software GL (llvmpipe) renders about 2.5x faster (bench/render.py).
    antialias: bool = field(default=False, metadata={"help": "multisampled edges (slower on CPU GL)"})
    save_depth: bool = field(default=True, metadata={"help": "store 16-bit depth PNGs (millimetres)"})
    workers: int = field(default=0, metadata={"min": 0, "max": 256, "help": "render processes; 0 = cores"})
    # Who runs the per-object work: `pool`, this machine's processes (`workers` of them), or
    # `ray`, one Ray task per object on a Ray cluster. Neither changes a pixel.
    executor: Literal["pool", "ray"] = "pool"
    # ray: None starts a local Ray on this machine (`workers` CPUs; 0 = cores); "auto" joins
    # the cluster this machine is part of; "HOST:PORT" or "ray://HOST:PORT" joins that one.
    ray_address: Optional[str] = None
    ray_cpus_per_task: float = field(default=1.0, metadata={"min": 0.01, "max": 1024.0,
                                                            "help": "Ray CPUs per object task"})
    ray_gpus_per_task: float = field(default=0.0, metadata={"min": 0.0, "max": 64.0,
                                                            "help": "Ray GPUs per object task (Cycles on GPUs)"})
    ray_max_retries: int = field(default=3, metadata={"min": 0, "max": 100,
                                                      "help": "retries of a task whose worker died"})
    seed: int = field(default=0, metadata={"min": 0})
    max_faces: int = field(default=1_000_000, metadata={"min": 1, "help": "objects above are rejected"})
    png_compression: int = field(default=1, metadata={"min": 0, "max": 9, "help": "cv2 PNG level"})
    blender: BlenderConfig = BlenderConfig()

    def __post_init__(self) -> None:
        _check_range("render.radius_range", self.radius_range, lo=0.5)
        _check_range("render.elevation_range_deg", self.elevation_range_deg, -90.0, 90.0)
        _check_range("render.roll_range_deg", self.roll_range_deg, -180.0, 180.0)
        _check_range("render.light_intensity_range", self.light_intensity_range, lo=0.0)
        _check_range("render.light_elevation_range_deg", self.light_elevation_range_deg, -90.0, 90.0)
        _check_range("render.ambient_range", self.ambient_range, lo=0.0)
        # The object (longest side 1, centred) must lie in front of the near plane.
        if self.radius_range[0] <= 0.5 * 3 ** 0.5 + 0.05:
            raise ValueError(f"render.radius_range: {list(self.radius_range)!r} puts the camera inside the "
                             f"object's bounding sphere (radius 0.87); use a low end > 0.92")
