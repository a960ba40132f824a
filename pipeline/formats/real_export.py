"""Writers of the render stage's views (any backend) as real-image datasets: BOP and CO3D v2.

    python -m pipeline.formats.real_export bop  --views data/views --out /tmp/lm [--meshes data/meshes/index.parquet]
    python -m pipeline.formats.real_export co3d --views data/views --out /tmp/co3d [--trim-top 16]

BOP: one object per scene, the object at the origin, so the project's own renders are a BOP
fixture with known poses (``cam_R_m2c`` = the rendered R). CO3D: one sequence per object, the
cameras through PyTorch3D's convention (:func:`pipeline.formats.co3d.pytorch3d_from_opencv`). The
readers (``pipeline.formats.bop``, ``pipeline.formats.co3d``) must give the rendered poses back: the tests'
fixtures. Kept apart from the readers so that the evaluation does not depend on the render stack.
"""
from __future__ import annotations

import argparse
import gzip
import json
import logging
import sys
from collections import defaultdict
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

import cv2
import numpy as np

from pipeline.formats.bop import MM_PER_UNIT
from pipeline.formats.co3d import pytorch3d_from_opencv
from pipeline.files import write_atomic
from pipeline.rendering.views import decode_mask, decode_rgb, encode_png, read_views

if TYPE_CHECKING:
    import trimesh

log = logging.getLogger("pipeline.formats.real_export")


# --- writing: the render's views as a BOP dataset --------------------------------------------

def _mask_box(mask: np.ndarray) -> list[int]:
    x, y, w, h = cv2.boundingRect(mask.astype(np.uint8))
    return [int(x), int(y), int(w), int(h)]


def export_bop(views_dir: Path, root: Path, obj_ids: Mapping[str, int] | None = None, split: str = "test",
               meshes: Mapping[str, "trimesh.Trimesh"] | None = None) -> dict[str, int]:
    """Write the views of ``views_dir`` (the render stage's output) as ``root/split/<obj_id>/``; {object_id: obj_id}.

    One scene per object (as BOP's lm), image id = view number, one instance per image (the
    object at the origin, so ``cam_R_m2c`` is the view's R and ``cam_t_m2c = -R C`` in mm).
    Nothing occludes the object: ``mask_visib`` = ``mask`` = the render's mask, ``bbox_obj`` =
    ``bbox_visib`` = its box (a box that leaves the image is clipped to it, unlike BOP's). ``obj_ids``
    defaults to 1, 2, ... in object-id order; ``meshes`` (object_id -> the normalised mesh the
    render drew, ``pipeline.meshsets.loading.load_normalized_mesh``) adds
    ``models/obj_NNNNNN.ply`` in mm and ``models_info.json``.
    """
    table = read_views(Path(views_dir))
    records = table.select(["object_id", "view", "rgb_png", "mask_png", "depth_png", "R", "K", "cam_pos"]).to_pylist()
    objects = sorted({r["object_id"] for r in records})
    obj_ids = dict(obj_ids) if obj_ids is not None else {o: i + 1 for i, o in enumerate(objects)}
    scenes: dict[str, dict[str, dict]] = {}
    for r in records:
        scene_dir = Path(root) / split / f"{obj_ids[r['object_id']]:06d}"
        doc = scenes.setdefault(str(scene_dir), {"scene_camera": {}, "scene_gt": {}, "scene_gt_info": {}})
        for sub in ("rgb", "mask", "mask_visib", "depth"):
            (scene_dir / sub).mkdir(parents=True, exist_ok=True)
        key, name = str(r["view"]), f"{r['view']:06d}"
        mask = decode_mask(r["mask_png"])
        mask_png = encode_png(mask.astype(np.uint8) * 255, 1)  # BOP masks: 8-bit 0 / 255
        write_atomic(scene_dir / "rgb" / f"{name}.png", r["rgb_png"])
        write_atomic(scene_dir / "mask" / f"{name}_000000.png", mask_png)
        write_atomic(scene_dir / "mask_visib" / f"{name}_000000.png", mask_png)
        if r["depth_png"]:  # uint16 mm at 1000 per unit (pipeline.pairs.shards.DEPTH_SCALE): depth_scale 1
            write_atomic(scene_dir / "depth" / f"{name}.png", r["depth_png"])
        R = np.asarray(r["R"], dtype=np.float64).reshape(3, 3)
        t = -R @ np.asarray(r["cam_pos"], dtype=np.float64) * MM_PER_UNIT
        box, area = _mask_box(mask), int(mask.sum())
        doc["scene_camera"][key] = {"cam_K": list(map(float, r["K"])), "depth_scale": 1.0}
        doc["scene_gt"][key] = [{"cam_R_m2c": R.reshape(-1).tolist(), "cam_t_m2c": t.tolist(),
                                 "obj_id": obj_ids[r["object_id"]]}]
        doc["scene_gt_info"][key] = [{"bbox_obj": box, "bbox_visib": box, "px_count_all": area,
                                      "px_count_visib": area, "px_count_valid": area, "visib_fract": 1.0}]
    for scene_dir, doc in scenes.items():
        for name, content in doc.items():
            write_atomic(Path(scene_dir) / f"{name}.json", json.dumps(content, indent=1) + "\n")
    if meshes:
        _export_models(Path(root) / "models", {obj_ids[o]: p for o, p in meshes.items() if o in obj_ids})
    return obj_ids


def _export_models(models_dir: Path, meshes: Mapping[int, "trimesh.Trimesh"]) -> None:
    models_dir.mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, mesh in sorted(meshes.items()):
        mesh = mesh.copy()
        mesh.apply_scale(MM_PER_UNIT)
        mesh.export(models_dir / f"obj_{obj_id:06d}.ply")
        lo, hi = mesh.bounds
        hull = np.asarray(mesh.convex_hull.vertices)  # the farthest two vertices lie on the hull
        diameter = float(np.max(np.linalg.norm(hull[:, None] - hull[None], axis=-1)))
        info[str(obj_id)] = {"diameter": diameter, **{f"min_{a}": float(v) for a, v in zip("xyz", lo)},
                             **{f"size_{a}": float(v) for a, v in zip("xyz", hi - lo)}}
    write_atomic(models_dir / "models_info.json", json.dumps(info, indent=1) + "\n")


def main_bop(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Write the render stage's views as a BOP-format dataset.")
    parser.add_argument("--views", type=Path, default=Path("data/views"), help="render output folder")
    parser.add_argument("--out", type=Path, required=True, help="BOP dataset folder to write")
    parser.add_argument("--split", default="test")
    parser.add_argument("--meshes", type=Path, help="mesh index (data/meshes/index.parquet): also write models/")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    meshes = None
    if args.meshes is not None:
        import pyarrow.parquet as pq

        from pipeline.meshsets.loading import load_normalized_mesh
        rows = pq.read_table(args.meshes, columns=["object_id", "mesh_path", "transform", "status"]).to_pylist()
        meshes = {r["object_id"]: load_normalized_mesh(r["mesh_path"], r["transform"]) for r in rows
                  if r["status"] == "ok"}
    ids = export_bop(args.views, args.out, split=args.split, meshes=meshes)
    log.info("wrote %d objects to %s/%s", len(ids), args.out, args.split)
    return 0


# --- writing: the render's views as a CO3D-format fixture -------------------------------------

def export_co3d(views_dir: Path, root: Path, trim_top: int = 0) -> dict[str, list[str]]:
    """Write the views of ``views_dir`` as CO3D v2: one sequence per object, its category the view's; {category: sequences}.

    Cameras go through :func:`pytorch3d_from_opencv` (``ndc_isotropic``). ``trim_top`` cuts
    that many rows off the top of every image (K's cy moves up with it), so the fixture's
    photos are not square and the principal point is off centre, as in a real video.
    Images are PNG (lossless, so the fixture is exact); real CO3D frames are JPEG.
    """
    table = read_views(Path(views_dir))
    records = table.select(["object_id", "category", "view", "rgb_png", "mask_png", "R", "K", "cam_pos"]).to_pylist()
    frames, sequences = defaultdict(list), defaultdict(list)
    for r in records:
        category, sequence = r["category"], r["object_id"]
        rgb, mask = decode_rgb(r["rgb_png"])[trim_top:], decode_mask(r["mask_png"])[trim_top:]
        K = np.asarray(r["K"], dtype=np.float64).reshape(3, 3).copy()
        K[1, 2] -= trim_top
        R = np.asarray(r["R"], dtype=np.float64).reshape(3, 3)
        R_p3d, T_p3d, focal, principal = pytorch3d_from_opencv(R, -R @ np.asarray(r["cam_pos"]), K, mask.shape)
        image_path = f"{category}/{sequence}/images/frame{r['view']:06d}.png"
        mask_path = f"{category}/{sequence}/masks/frame{r['view']:06d}.png"
        for path, data in ((image_path, encode_png(np.ascontiguousarray(rgb[..., ::-1]), 1)),
                           (mask_path, encode_png(mask.astype(np.uint8) * 255, 1))):
            (Path(root) / path).parent.mkdir(parents=True, exist_ok=True)
            write_atomic(Path(root) / path, data)
        frames[category].append({
            "sequence_name": sequence, "frame_number": int(r["view"]), "frame_timestamp": float(r["view"]),
            "image": {"path": image_path, "size": [int(mask.shape[0]), int(mask.shape[1])]},
            "mask": {"path": mask_path, "mass": float(mask.sum())}, "depth": None,
            "viewpoint": {"R": R_p3d.tolist(), "T": T_p3d.tolist(), "focal_length": focal.tolist(),
                          "principal_point": principal.tolist(), "intrinsics_format": "ndc_isotropic"},
            "meta": {}})
        if sequence not in sequences[category]:
            sequences[category].append(sequence)
    for category, entries in frames.items():
        write_jgz(Path(root) / category / "frame_annotations.jgz", entries)
        write_jgz(Path(root) / category / "sequence_annotations.jgz",
                  [{"sequence_name": s, "category": category, "video": None, "point_cloud": None,
                    "viewpoint_quality_score": 1.0} for s in sorted(sequences[category])])
    return {c: sorted(s) for c, s in sorted(sequences.items())}


def write_jgz(path: Path, data: list) -> None:
    """gzip JSON without a timestamp in the header (mtime=0): the same annotations give the same bytes."""
    write_atomic(path, gzip.compress(json.dumps(data).encode(), mtime=0))


def main_co3d(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Write the render stage's views as a CO3D v2 fixture.")
    parser.add_argument("--views", type=Path, default=Path("data/views"), help="render output folder")
    parser.add_argument("--out", type=Path, required=True, help="CO3D root to write")
    parser.add_argument("--trim-top", type=int, default=0, help="rows cut off the top (non-square photos)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    written = export_co3d(args.views, args.out, args.trim_top)
    log.info("wrote %s", ", ".join(f"{c}: {len(s)} sequences" for c, s in written.items()))
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"bop": main_bop, "co3d": main_co3d}
    if not argv or argv[0] not in commands:
        print("usage: python -m pipeline.formats.real_export {bop,co3d} --views DIR --out DIR [...]", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    sys.exit(main())
