"""Stage ``eval_sets``: the extra mesh sets of ``evaluate.mesh_sets``, as test pairs a trained model is scored on.

    python -m pipeline.stages.eval_sets [--params params.yaml] --out data/eval_sets --work data/eval_sets.work

Each set (a name and a source: the generator under other settings, the pinned development set
``pybullet_data``, a folder or a CSV manifest) is indexed and validated as the meshes stage does,
rendered with the same ``render:`` settings and packed with the same ``pack:`` settings (a set may
name its own ``views_per_object`` and ``pairs_per_object``); every object is a test object. Writes ``OUT/<name>/test/`` (a packed split, what ``evaluate`` reads) and
``OUT/<name>/index.parquet`` and ``OUT/<name>/symmetries.json`` (each object's appearance
symmetries, for the error up to them: ``pipeline.meshsets.symmetry``). The work folder keeps meshes, downloads and finished renders between
runs, so an interrupted stage resumes and a new set renders alone.
"""
from __future__ import annotations

import hashlib
import json
import logging
import shutil
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import pyarrow as pa
from tqdm import tqdm

from pipeline.meshsets import pybullet as pybullet_set
from pipeline.cli import path_field, run_stage
from pipeline.meshsets.index import write_index
from pipeline.files import write_atomic
from pipeline.meshsets.loading import MeshSetError, load_normalized_parts
from pipeline.meshsets.sources import build_index
from pipeline.pairs.packing import PackError, ViewSource, load_backgrounds, pack_split
from pipeline.params import MeshesConfig, MeshSetSpec, PackConfig, Params, ShapeFamilies
from pipeline.rendering.run import render_index
from pipeline.meshsets.symmetry import appearance_symmetries
from render.config import RenderConfig

log = logging.getLogger("pipeline.stages.eval_sets")
SECTIONS = ("evaluate", "render", "pack")  # the params sections this stage reads (dvc.yaml: its params)
SYMMETRIES = "symmetries.json"  # beside each set's test/: every object's appearance symmetries (pipeline.meshsets.symmetry)


@dataclass(frozen=True)
class EvalSetsPaths:
    out: Path = path_field("folder of the packed sets: OUT/<name>/test/")
    work: Path = path_field("work folder: meshes, downloads and renders kept between runs")


def meshes_config(spec: MeshSetSpec, work: Path) -> MeshesConfig:
    """The meshes-stage settings that index ``spec``'s objects."""
    if spec.source == "procedural":
        return MeshesConfig(source="procedural", seed=spec.seed, objects_per_category=spec.objects_per_category,
                            assemblies=0, shape_families=ShapeFamilies(), categories=spec.categories,
                            appearance=spec.appearance, appearance_categories=())  # the set's look on all its objects
    if spec.source == "pybullet_data":
        return MeshesConfig(source=str(pybullet_set.fetch(work / "pybullet_data")))
    return MeshesConfig(source=spec.source)


def set_render_pack(spec: MeshSetSpec, params: Params) -> tuple[RenderConfig, PackConfig]:
    """The ``render:`` and ``pack:`` settings of one set: the main set's, with the set's own views and pairs
    per object where it names them."""
    render, pack = params.render, params.pack
    if spec.views_per_object is not None:
        render = replace(render, views_per_object=spec.views_per_object)
    if spec.pairs_per_object is not None:
        pack = replace(pack, eval_pairs_per_object=spec.pairs_per_object)
    return render, pack


def object_symmetries(rows: list[dict], objects: dict[str, str]) -> dict[str, list[list[float]]]:
    """{object id: its appearance symmetries as row-major 3x3 rotations (the identity first)}."""
    out = {}
    for row in tqdm([r for r in rows if r["object_id"] in objects], desc="symmetries", unit="obj", disable=None):
        parts = load_normalized_parts(row["mesh_path"], row["transform"])
        out[row["object_id"]] = [[round(float(v), 6) for v in S.reshape(-1)] for S in appearance_symmetries(parts)]
    symmetric = sum(len(s) > 1 for s in out.values())
    log.info("symmetries: %d of %d objects look the same under some rotation", symmetric, len(out))
    return out


def build_set(spec: MeshSetSpec, params: Params, out: Path, work: Path) -> dict:
    """Index, render and pack one set; returns its test manifest."""
    set_work = work / spec.name
    table = build_index(meshes_config(spec, work), set_work / "meshes", min_categories=1)  # no split: one will do
    rows = [r for r in table.to_pylist() if r["status"] == "ok"]
    if spec.categories and spec.source != "procedural":
        rows = [r for r in rows if r["category"] in spec.categories]
    if not rows:
        raise MeshSetError(f"evaluate.mesh_sets {spec.name}: no usable object")
    render, pack = set_render_pack(spec, params)
    if render.backend == "views_release":  # imported renders exist for the main set only: these are drawn
        log.info("%s: render.backend is views_release; rendering this set with pyrender", spec.name)
        render = replace(render, backend="pyrender")
    summary, manifest = render_index(rows, render, set_work / "views")
    log.info("%s: %d objects rendered now, %d already done, %d rejected", spec.name, summary.rendered,
             summary.skipped, manifest["rejected"])
    objects = {s["object_id"]: s["category"] for s in manifest["shards"]}
    digest = hashlib.sha256(json.dumps(sorted(objects.items())).encode()).hexdigest()
    target = out / spec.name
    staging = out / f".{spec.name}.tmp"
    shutil.rmtree(staging, ignore_errors=True)
    test = pack_split("test", objects, ViewSource.open(set_work / "views"), pack, staging / "test",
                      load_backgrounds(pack.background_dir), digest)
    write_index(pa.Table.from_pylist(table.to_pylist(), schema=table.schema), staging / "index.parquet")
    write_atomic(staging / SYMMETRIES, (json.dumps(object_symmetries(rows, objects), indent=0) + "\n").encode())
    shutil.rmtree(target, ignore_errors=True)
    staging.rename(target)
    counts = test["counts"]
    log.info("%s: %d pairs of %d objects in %d categories", spec.name, counts["pairs"], counts["objects"],
             len(test["categories"]))
    return test


def run(params: Params, paths: EvalSetsPaths) -> dict:
    paths.out.mkdir(parents=True, exist_ok=True)
    wanted = {spec.name for spec in params.evaluate.mesh_sets}
    for stale in [p for p in paths.out.iterdir() if p.is_dir() and p.name not in wanted]:
        shutil.rmtree(stale)  # a set taken out of params leaves no section behind
    manifests = {}
    for spec in params.evaluate.mesh_sets:
        try:
            manifests[spec.name] = build_set(spec, params, paths.out, paths.work)
        except (MeshSetError, PackError, pybullet_set.ExternalSetError) as err:
            raise SystemExit(f"evaluate.mesh_sets {spec.name} ({spec.source}): {err}") from None
    return manifests


def main(argv=None) -> int:
    return run_stage(__doc__.splitlines()[0], EvalSetsPaths, SECTIONS, run, log, argv)


if __name__ == "__main__":
    sys.exit(main())
