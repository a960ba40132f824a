"""render.blender.device: which device Cycles traces on, and a clear error for a GPU kind that is not there."""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field

import pytest

from render import BlenderConfig, RenderConfig
from render.blender_backend import choose_cycles_device

# Blender finds a GPU through its driver's library; without the device node there is none.
HAS_GPU = any(os.path.exists(p) for p in ("/dev/nvidia0", "/dev/kfd"))  # NVIDIA, AMD


@dataclass
class FakeDevice:
    name: str
    type: str
    use: bool = True


@dataclass
class FakePreferences:
    """The Cycles add-on preferences as Blender lists them: the CPU always, GPUs per kind."""

    gpus: dict[str, list[str]]
    compute_device_type: str = "NONE"
    devices: list[FakeDevice] = field(default_factory=list)

    def refresh_devices(self) -> None:
        kind = self.compute_device_type
        self.devices = [FakeDevice(name, kind) for name in self.gpus.get(kind, [])] + [FakeDevice("Xeon", "CPU")]


def test_auto_takes_the_first_gpu_kind_blender_sees_and_only_its_devices():
    preferences = FakePreferences({"CUDA": ["GPU A", "GPU B"], "HIP": ["Radeon"]})
    assert choose_cycles_device(preferences, "auto") == ("GPU", "CUDA (GPU A, GPU B)")
    assert preferences.compute_device_type == "CUDA"
    assert [(d.name, d.use) for d in preferences.devices] == [("GPU A", True), ("GPU B", True), ("Xeon", False)]
    assert choose_cycles_device(FakePreferences({"OPTIX": ["H100"], "CUDA": ["H100"]}), "auto")[1] == "OPTIX (H100)"
    assert choose_cycles_device(FakePreferences({"HIP": ["Radeon"]}), "hip") == ("GPU", "HIP (Radeon)")


def test_auto_without_a_gpu_is_the_cpu_and_a_named_kind_is_an_error():
    none = FakePreferences({"CUDA": ["GPU A"]})
    assert choose_cycles_device(FakePreferences({}), "auto") == (
        "CPU", "CPU (Blender sees no OPTIX, CUDA, HIP device)")
    with pytest.raises(RuntimeError, match="'optix' requested but Blender sees no OPTIX device"):
        choose_cycles_device(none, "optix")
    assert choose_cycles_device(none, "cpu")[0] == "CPU"


@pytest.mark.skipif(HAS_GPU, reason="this machine has a GPU: auto would take it")
def test_real_blender_auto_renders_on_the_cpu_here_and_the_stage_says_so(tmp_path, caplog):
    import trimesh

    from pipeline.rendering.run import render_index

    mesh = tmp_path / "box.glb"
    mesh.write_bytes(trimesh.creation.box(extents=(1.0, 0.5, 0.3)).export(file_type="glb"))
    config = RenderConfig(image_size=16, views_per_object=1, backend="blender",
                          blender=BlenderConfig(engine="cycles", samples=1))
    rows = [{"object_id": "box", "category": "c", "mesh_path": str(mesh), "status": "ok"}]
    with caplog.at_level(logging.INFO, logger="pipeline"):
        summary, _ = render_index(rows, config, tmp_path / "views", workers=1, progress=False)
    assert summary.rendered == 1
    assert summary.devices == {"CPU (Blender sees no OPTIX, CUDA, HIP device)": 1}
    assert any(r.getMessage().startswith("render device: CPU (Blender sees no OPTIX, CUDA, HIP device)")
               for r in caplog.records)


@pytest.mark.skipif(HAS_GPU, reason="this machine has a GPU")
def test_real_blender_cuda_without_a_gpu_fails_the_stage_clearly(tmp_path):
    from pipeline.rendering.tasks import RenderError
    from pipeline.rendering.run import render_index

    config = RenderConfig(image_size=16, views_per_object=1, backend="blender",
                          blender=BlenderConfig(engine="cycles", samples=1, device="cuda"))
    rows = [{"object_id": "a", "category": "c", "mesh_path": "unused.glb", "status": "ok"}]
    with pytest.raises(RenderError, match="render.blender.device: 'cuda' requested but Blender sees no CUDA device"):
        render_index(rows, config, tmp_path / "views", workers=1, progress=False)
    assert not list((tmp_path / "views").glob("views-*.arrow"))
