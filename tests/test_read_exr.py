"""render.blender_backend.read_exr: what OpenEXR writes comes back exactly, damage is a clear error.

Files are written with the OpenEXR library itself, in the layouts Blender produces (one part,
or one part per pass with full channel names) and with compression Blender can be asked for.
"""
from __future__ import annotations

import re

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from render.blender_backend import read_exr

HEIGHT, WIDTH = 7, 12  # not square: a transposed or flipped read cannot pass


def planes(seed: int, names: list[str]) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {name: rng.normal(0.0, 10.0, (HEIGHT, WIDTH)).astype(np.float32) for name in names}
    first = out[names[0]]
    first[0, 0], first[0, 1], first[-1, -1] = np.inf, 0.0, -1e-30  # distinct rows and corners
    return out


COMBINED = [f"ViewLayer.Combined.{c}" for c in "RGBA"]
DEPTH = ["ViewLayer.Depth.Z"]
COMPRESSIONS = [pytest.param(OpenEXR.NO_COMPRESSION, id="none"),
                pytest.param(OpenEXR.ZIP_COMPRESSION, id="zip"),
                pytest.param(OpenEXR.PIZ_COMPRESSION, id="piz")]


def header(compression) -> dict:
    return {"compression": compression, "type": OpenEXR.scanlineimage}


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_single_part_channels_come_back_exactly(tmp_path, compression):
    path = str(tmp_path / "single.exr")
    written = planes(0, COMBINED)
    OpenEXR.File(header(compression), dict(written)).write(path)
    read = read_exr(path)
    assert sorted(read) == sorted(written)
    for name, plane in written.items():
        assert read[name].dtype == np.float32 and read[name].shape == (HEIGHT, WIDTH)
        assert np.array_equal(read[name], plane), name


@pytest.mark.parametrize("compression", COMPRESSIONS)
def test_every_part_of_a_multipart_file_comes_back_exactly(tmp_path, compression):
    path = str(tmp_path / "multi.exr")
    combined, depth = planes(1, COMBINED), planes(2, DEPTH)
    OpenEXR.File([OpenEXR.Part(header(compression), dict(combined), "ViewLayer.Combined"),
                  OpenEXR.Part(header(compression), dict(depth), "ViewLayer.Depth")]).write(path)
    read = read_exr(path)
    assert sorted(read) == sorted(COMBINED + DEPTH)
    for name, plane in {**combined, **depth}.items():
        assert np.array_equal(read[name], plane), name


def test_half_float_channels_are_widened_to_float32(tmp_path):
    path = str(tmp_path / "half.exr")
    half = planes(3, ["Y"])["Y"].astype(np.float16)
    OpenEXR.File(header(OpenEXR.ZIP_COMPRESSION), {"Y": half}).write(path)
    read = read_exr(path)["Y"]
    assert read.dtype == np.float32 and np.array_equal(read, half.astype(np.float32))


@pytest.mark.parametrize("kind", ["png", "random", "empty"])
def test_a_file_that_is_not_exr_is_a_value_error_naming_it(tmp_path, kind):
    path = tmp_path / f"view.{kind}"
    if kind == "png":
        Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(path, format="PNG")
    else:
        path.write_bytes(np.random.default_rng(4).bytes(3000) if kind == "random" else b"")
    with pytest.raises(ValueError, match=re.escape(f"{path}: not an OpenEXR file")):
        read_exr(str(path))


def test_a_damaged_header_is_a_value_error_naming_the_file(tmp_path):
    path = tmp_path / "bad.exr"
    path.write_bytes(b"\x76\x2f\x31\x01" + np.random.default_rng(5).bytes(500))
    with pytest.raises(ValueError, match=re.escape(f"{path}: cannot read OpenEXR")):
        read_exr(str(path))


@pytest.mark.parametrize("cut", [100, 1000])
def test_a_truncated_multipart_file_is_an_error_not_a_missing_pass(tmp_path, cut):
    """The library drops a part whose chunks it cannot read (with a warning only)."""
    path = tmp_path / "cut.exr"
    OpenEXR.File([OpenEXR.Part(header(OpenEXR.NO_COMPRESSION), planes(6, COMBINED), "ViewLayer.Combined"),
                  OpenEXR.Part(header(OpenEXR.NO_COMPRESSION), planes(7, DEPTH), "ViewLayer.Depth")]).write(str(path))
    data = path.read_bytes()
    path.write_bytes(data[:len(data) - cut])
    with pytest.raises(ValueError, match=re.escape(f"{path}: OpenEXR pixels incomplete")):
        read_exr(str(path))
