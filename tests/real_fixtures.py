"""Real-image fixtures the project writes itself: 3 procedural objects rendered by pyrender (64 px,
8 views), exported as a BOP dataset and as CO3D v2. Imported by the real-image test modules."""
from __future__ import annotations


import numpy as np
import pytest

from pipeline.meshsets.sources import build_index
from pipeline.meshsets.loading import load_normalized_mesh
from pipeline.params import MeshesConfig
from pipeline.rendering.run import render_index
from pipeline.rendering.views import read_views
from render import RenderConfig

CATEGORIES = ("car", "chair", "mug")
RENDER = RenderConfig(image_size=64, views_per_object=8, workers=1)
TRIM_TOP = 6  # rows the CO3D fixture cuts off: non-square photos, principal point off centre


@pytest.fixture(scope="session")
def rendered(tmp_path_factory) -> dict:
    """{"views": render output folder, "meshes": {object_id: mesh}, "records": {(object_id, view): row}}."""
    base = tmp_path_factory.mktemp("real_fixture")
    rows = build_index(MeshesConfig(objects_per_category=1, categories=CATEGORIES), base / "meshes").to_pylist()
    summary, _ = render_index(rows, RENDER, base / "views", progress=False)
    assert summary.rendered == len(CATEGORIES)
    records = {(r["object_id"], r["view"]): r for r in read_views(base / "views").to_pylist()}
    return {"base": base, "views": base / "views", "records": records,
            "meshes": {r["object_id"]: load_normalized_mesh(r["mesh_path"], r["transform"]) for r in rows}}


def rotation(record: dict) -> np.ndarray:
    return np.asarray(record["R"], dtype=np.float64).reshape(3, 3)


def intrinsics(record: dict) -> np.ndarray:
    return np.asarray(record["K"], dtype=np.float64).reshape(3, 3)
