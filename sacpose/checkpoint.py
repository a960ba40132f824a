"""The trained-model file: weights plus the configuration that builds them.

``models/sacpose.pt`` is a dict: ``version`` (this module's FORMAT_VERSION), ``model``
(state dict), ``params`` (the full resolved params as plain YAML types; ``model`` and
``loss`` sections rebuild the network), ``split_digest`` and any further metadata the caller
passes. The training stage keeps the git commit out of it (in a sidecar file), so that the
same code and data give the same model bytes.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import torch

from .config import LossConfig, ModelConfig
from .confidence import Calibration
from .model import SACPose

FORMAT_VERSION = 1
# Fields added after files of this version were written, with the value that builds those files'
# models (a field's default may since have changed: model.match_grid defaults to 8 now).
FIELDS_ADDED_LATER = {ModelConfig: {"match_grid": 0, "svd_centre": False, "fine_depth": 0, "matcher": "softmax",
                                    "match_context": False, "test_time_views": "given", "triangulate_iters": 0,
                                    "triangulate_train": False, "refine_grid": 0},
                      LossConfig: {"matchability_weight": 0.0}}


class CheckpointError(ValueError):
    """A model file that cannot be used, with the reason."""


def _config(cls, section: dict | None, path: Path):
    fields = {f.name for f in dataclasses.fields(cls)}
    section = dict(section or {})
    unknown = sorted(set(section) - fields)
    if unknown:
        raise CheckpointError(f"{path}: {cls.__name__} fields {', '.join(unknown)} are unknown to this code "
                              f"(written by a newer version?)")
    section = {**FIELDS_ADDED_LATER.get(cls, {}), **section}
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in section.items()})


def save_model(path: Path, model: SACPose, params: dict, **meta: Any) -> None:
    """Write the model file atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if model.calibration is not None:
        meta = {"confidence_calibration": model.calibration.to_dict(), **meta}
    torch.save({"version": FORMAT_VERSION, "model": model.state_dict(), "params": params, **meta}, tmp)
    os.replace(tmp, path)


def load_model(path: Path, device: torch.device | str = "cpu") -> tuple[SACPose, dict]:
    """The model in eval mode and the file's metadata; CheckpointError says what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: model file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file
        raise CheckpointError(f"{path}: not a readable model file ({type(err).__name__}: {err})") from None
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"{path}: not a SAC-Pose model file (no 'model' entry)")
    version = state.get("version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: model file format version {version!r}, this code reads version "
                              f"{FORMAT_VERSION}; retrain with this code or use the code version that wrote "
                              f"it (models/sacpose.provenance.json beside the file names the commit)")
    params = state.get("params") or {}
    # The stored weights replace any pretrained backbone: do not require that file here.
    model_cfg = dataclasses.replace(_config(ModelConfig, params.get("model"), path), backbone_weights=None)
    model = SACPose(model_cfg, _config(LossConfig, params.get("loss"), path))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the stored model config: {err}") from None
    if state.get("confidence_calibration"):
        model.calibration = Calibration(**state["confidence_calibration"])
    meta = {k: v for k, v in state.items() if k != "model"}
    return model.to(device).eval(), meta
