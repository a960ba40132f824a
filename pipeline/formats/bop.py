"""BOP-format datasets (LINEMOD as ``lm``, LM-O, YCB-V, T-LESS): the reader.

(The writer of the render's views as BOP is ``pipeline.formats.real_export``: the evaluation reads
photos without depending on the render stack.)

Layout (docs/protocol.md, "Data formats and protocols")::

    <root>/<split>/<scene>/scene_camera.json   per image: cam_K (row-major 3x3), depth_scale
                          /scene_gt.json       per image: [{cam_R_m2c, cam_t_m2c (mm), obj_id}, ...]
                          /scene_gt_info.json  per image: [{bbox_obj, bbox_visib, visib_fract, ...}, ...]
                          /rgb/NNNNNN.png      (or .jpg)
                          /mask_visib/NNNNNN_KKKKKK.png   KKKKKK = index of the instance in scene_gt
    <root>/models/obj_NNNNNN.ply, models_info.json

``cam_R_m2c`` maps model coordinates to the OpenCV camera (x right, y down, z forward), so it
is the project's world-to-camera R with the world = the model frame. The reader is strict
about what the evaluation needs (a missing annotation file, a K that is not invertible, a
rotation that is not one: :class:`BopError` naming the file) and counts what it can do
without (an instance whose image or mask file is missing is skipped, counted and logged).
"""
from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np


log = logging.getLogger("pipeline.formats.bop")

# BOP object ids of LINEMOD (lm); the paper's 13 leave out bowl (3) and cup (7).
LM_OBJECTS = {1: "ape", 2: "benchvise", 3: "bowl", 4: "cam", 5: "can", 6: "cat", 7: "cup", 8: "driller", 9: "duck",
              10: "eggbox", 11: "glue", 12: "holepuncher", 13: "iron", 14: "lamp", 15: "phone"}
LM_TRAIN_OBJECTS = ("ape", "can", "eggbox", "glue", "holepuncher", "iron", "lamp", "phone")  # the paper's 8
ROTATION_TOLERANCE = 1e-3  # |R R^T - I|: BOP stores 8 significant digits, far inside this
MIN_ABS_DET_K = 1e-9
MM_PER_UNIT = 1000.0  # the writer's scale: render units (object longest side 1) to BOP millimetres


class BopError(ValueError):
    """A BOP folder the reader cannot use; the message names the file and what is wrong."""


@dataclass(frozen=True)
class BopInstance:
    """One annotated object instance in one image."""

    scene: str
    image_id: int
    instance: int          # index in the image's scene_gt list (the KKKKKK of its mask file)
    obj_id: int
    K: np.ndarray          # (3, 3) pixels
    R: np.ndarray          # (3, 3) cam_R_m2c: model -> OpenCV camera
    t_mm: np.ndarray       # (3,) cam_t_m2c
    bbox_obj: tuple[int, int, int, int]    # x, y, w, h of the whole projected object (may leave the image)
    bbox_visib: tuple[int, int, int, int]  # x, y, w, h of its visible part
    visib_fract: float
    rgb_path: Path
    mask_path: Path


@dataclass
class BopRead:
    """What :func:`read_bop` found: the usable instances and the count of each kind of skip."""

    instances: list[BopInstance]
    skipped: Counter = field(default_factory=Counter)  # reason -> instances left out


def object_label(name: str) -> str:
    """How an entry of ``linemod.objects`` labels its rows: a name as given, an id as ``obj_000006``."""
    return f"obj_{int(name):06d}" if name.isdigit() else name


def resolve_object_ids(names: Iterable[str]) -> list[int]:
    """BOP ids of LM names (``cat``) or ids given as text (``"6"``); an unknown name is a BopError."""
    by_name = {v: k for k, v in LM_OBJECTS.items()}
    ids = []
    for name in names:
        if name.isdigit():
            ids.append(int(name))
        elif name in by_name:
            ids.append(by_name[name])
        else:
            raise BopError(f"object {name!r}: neither a BOP id nor a LINEMOD name ({', '.join(LM_OBJECTS.values())})")
    return ids


def _load_json(path: Path) -> dict:
    if not path.is_file():
        raise BopError(f"{path}: missing (every BOP scene needs scene_camera.json, scene_gt.json and "
                       "scene_gt_info.json)")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise BopError(f"{path}: not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise BopError(f"{path}: expected a mapping of image ids, got {type(data).__name__}")
    return data


def _matrix(values, path: Path, what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.size != 9 or not np.all(np.isfinite(array)):
        raise BopError(f"{path}: {what} must be 9 finite numbers (row-major 3x3), got {values!r}")
    return array.reshape(3, 3)


def check_intrinsics(K: np.ndarray, path: Path, image_id: int) -> np.ndarray:
    """K itself; a K that cannot be inverted (zero focal length ...) is a BopError naming the file."""
    if abs(np.linalg.det(K)) < MIN_ABS_DET_K:
        raise BopError(f"{path}: image {image_id}: cam_K {K.reshape(-1).tolist()} is not invertible")
    return K


def check_rotation(R: np.ndarray, path: Path, image_id: int) -> np.ndarray:
    """The nearest rotation to R (SVD); R far from a rotation is a BopError naming the file."""
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
        raise BopError(f"{path}: image {image_id}: cam_R_m2c is not a rotation: {R.reshape(-1).tolist()}")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _image_file(folder: Path, image_id: int) -> Path:
    for suffix in (".png", ".jpg", ".jpeg", ".tif"):
        path = folder / f"{image_id:06d}{suffix}"
        if path.is_file():
            return path
    return folder / f"{image_id:06d}.png"


def read_scene(scene_dir: Path, obj_ids: set[int] | None, skipped: Counter, seen: set[int]) -> list[BopInstance]:
    """The instances of ``obj_ids`` (all when None) in one scene folder; adds every annotated id to ``seen``."""
    cameras = _load_json(scene_dir / "scene_camera.json")
    gts = _load_json(scene_dir / "scene_gt.json")
    infos = _load_json(scene_dir / "scene_gt_info.json")
    out = []
    for key in sorted(gts, key=int):
        image_id = int(key)
        seen.update(int(gt["obj_id"]) for gt in gts[key])
        entries = [(k, gt) for k, gt in enumerate(gts[key]) if obj_ids is None or int(gt["obj_id"]) in obj_ids]
        if not entries:
            continue
        if key not in cameras:
            raise BopError(f"{scene_dir / 'scene_camera.json'}: no entry for image {image_id} of scene_gt.json")
        K = check_intrinsics(_matrix(cameras[key].get("cam_K"), scene_dir / "scene_camera.json", "cam_K"),
                             scene_dir / "scene_camera.json", image_id)
        info = infos.get(key)
        if info is None or len(info) != len(gts[key]):
            raise BopError(f"{scene_dir / 'scene_gt_info.json'}: image {image_id} needs one entry per instance "
                           f"of scene_gt.json ({len(gts[key])})")
        rgb = _image_file(scene_dir / "rgb", image_id)
        for k, gt in entries:
            mask = scene_dir / "mask_visib" / f"{image_id:06d}_{k:06d}.png"
            missing = "missing_rgb" if not rgb.is_file() else "missing_mask" if not mask.is_file() else None
            if missing:
                if not skipped[missing]:
                    log.warning("%s: file not found; instance skipped (further such skips are counted)",
                                rgb if missing == "missing_rgb" else mask)
                skipped[missing] += 1
                continue
            R = check_rotation(_matrix(gt.get("cam_R_m2c"), scene_dir / "scene_gt.json", "cam_R_m2c"),
                               scene_dir / "scene_gt.json", image_id)
            try:
                out.append(BopInstance(
                    scene=scene_dir.name, image_id=image_id, instance=k, obj_id=int(gt["obj_id"]), K=K, R=R,
                    t_mm=np.asarray(gt["cam_t_m2c"], dtype=np.float64).reshape(3),
                    bbox_obj=tuple(int(v) for v in info[k]["bbox_obj"]),
                    bbox_visib=tuple(int(v) for v in info[k]["bbox_visib"]),
                    visib_fract=float(info[k].get("visib_fract", 1.0)), rgb_path=rgb, mask_path=mask))
            except (KeyError, TypeError, ValueError) as err:
                raise BopError(f"{scene_dir}: image {image_id} instance {k}: malformed scene_gt.json or "
                               f"scene_gt_info.json entry ({type(err).__name__}: {err})") from None
    return out


def read_bop(root: str | Path, split: str = "test", obj_ids: Iterable[int] | None = None) -> BopRead:
    """Every usable instance of ``obj_ids`` (all when None) in ``root/split/*/``, sorted by scene, image.

    A requested object with no usable instance is a BopError (a typo in the object list, or
    the wrong split, must not silently shrink the average over objects).
    """
    split_dir = Path(root) / split
    if not split_dir.is_dir():
        raise BopError(f"{split_dir}: no such folder (linemod.root must be a BOP dataset folder holding {split}/)")
    scenes = sorted(p for p in split_dir.iterdir() if p.is_dir())
    if not scenes:
        raise BopError(f"{split_dir}: no scene folders")
    wanted = None if obj_ids is None else set(int(i) for i in obj_ids)
    result, seen = BopRead([]), set()
    for scene in scenes:
        result.instances += read_scene(scene, wanted, result.skipped, seen)
    found = Counter(i.obj_id for i in result.instances)
    for obj_id in sorted(wanted or ()):
        if not found[obj_id]:
            skips = f" ({dict(result.skipped)} instances skipped for missing files)" if result.skipped else ""
            raise BopError(f"{split_dir}: object {obj_id} has no usable image in any "
                           f"scene_gt.json{skips}; objects annotated: {', '.join(map(str, sorted(seen))) or 'none'}")
    return result
