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
import typing
from pathlib import Path
from typing import Any

import torch

from .config import LossConfig, ModelConfig
from .confidence import Calibration
from .model import SACPose

# 2: every field of the config is stored. 1 (still read): files written while fields were being added,
# so a field may be absent, and some fields since removed may be present.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
# Fields added after version-1 files were written, with the value that builds those files' models (a
# field's default may since have changed: model.match_grid defaults to 8 now). Some were removed since
# (FIELDS_REMOVED): a version-1 file lacking one of those holds the value given here.
FIELDS_ADDED_LATER = {ModelConfig: {"match_grid": 0, "svd_centre": False, "fine_depth": 0, "matcher": "softmax",
                                    "match_context": False, "test_time_views": "given", "triangulate_iters": 0,
                                    "triangulate_train": False, "refine_grid": 0},
                      LossConfig: {"matchability_weight": 0.0}}
# Fields added since version 2 (which stores every field it knew): a file without one was written before the
# field existed and holds the model built with this value (model.mask_input: RGB alone, three input channels).
FIELDS_ADDED_SINCE_VERSION_2 = {ModelConfig: {"mask_input": False}}


def _uses_matching_head(section: dict) -> bool:
    """Whether a file's model had the matching head (model.points=match, regression=correspondence)."""
    return (section.get("points", ModelConfig.points) == "match"
            and section.get("regression", ModelConfig.regression) == "correspondence")


# Fields this code removed (docs/decisions.md): key -> (accepts(value, section), what it accepts). A file
# whose value is accepted holds the model this code builds: it loads with the key dropped; any other value
# is a CheckpointError (its model is one this code cannot build).
FIELDS_REMOVED = {
    ModelConfig: {
        # the matcher picked how the matching head matched; other heads had none
        "matcher": (lambda v, s: v == "dual_softmax" or not _uses_matching_head(s), "dual_softmax"),
        "sinkhorn_iters": (lambda v, s: True, "any value"),
        "match_context": (lambda v, s: v is False, "false"),
        "refine_grid": (lambda v, s: v == 0, "0"),
        "refine_dim": (lambda v, s: True, "any value"),
        "refine_window": (lambda v, s: True, "any value"),
    },
    LossConfig: {
        "matchability_weight": (lambda v, s: v == 0, "0.0"),
        "match_sigma": (lambda v, s: v == 0, "0.0"),
    },
}
# Values of kept fields this code removed: key -> the removed values.
VALUES_REMOVED = {ModelConfig: {"points": ("object",)}}
SECTIONS = {ModelConfig: "model", LossConfig: "loss"}


class CheckpointError(ValueError):
    """A model file that cannot be used, with the reason."""


def _removed(path: Path, cls, key: str, value, absent: bool, accepted: str, what: str = "option") -> CheckpointError:
    stored = "absent from the file, which makes it" if absent else "stored as"
    return CheckpointError(
        f"{path}: {SECTIONS[cls]}.{key} is {stored} {value!r}, but that {what} was removed from this code "
        f"(docs/decisions.md), which builds only {SECTIONS[cls]}.{key}={accepted}; use the code version that wrote "
        f"the file (models/sacpose.provenance.json beside it names the commit) or retrain")


def _config(cls, section: dict | None, path: Path, version: int = FORMAT_VERSION):
    fields = {f.name for f in dataclasses.fields(cls)}
    stored = dict(section or {})
    section = {**(FIELDS_ADDED_LATER.get(cls, {}) if version == 1 else {}), **FIELDS_ADDED_SINCE_VERSION_2.get(cls, {}),
               **stored}
    for key, (accepts, accepted) in FIELDS_REMOVED.get(cls, {}).items():
        if key in section:
            value = section.pop(key)
            if not accepts(value, section):
                raise _removed(path, cls, key, value, key not in stored, accepted)
    for key, values in VALUES_REMOVED.get(cls, {}).items():
        if section.get(key) in values:
            kept = typing.get_args(typing.get_type_hints(cls)[key])  # the Literal's values
            raise _removed(path, cls, key, section[key], False, " or ".join(map(str, kept)), "value")
    unknown = sorted(set(section) - fields)
    if unknown:
        raise CheckpointError(f"{path}: {cls.__name__} fields {', '.join(unknown)} are unknown to this code "
                              f"(written by a newer version?)")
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
    if version not in READABLE_VERSIONS:
        raise CheckpointError(f"{path}: model file format version {version!r}, this code reads version "
                              f"{FORMAT_VERSION}; retrain with this code or use the code version that wrote "
                              f"it (models/sacpose.provenance.json beside the file names the commit)")
    params = state.get("params") or {}
    # The stored weights replace any pretrained backbone: do not require that file here.
    model_cfg = dataclasses.replace(_config(ModelConfig, params.get("model"), path, version), backbone_weights=None)
    model = SACPose(model_cfg, _config(LossConfig, params.get("loss"), path, version))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"{path}: weights do not fit the stored model config: {err}") from None
    if state.get("confidence_calibration"):
        model.calibration = Calibration.from_dict(state["confidence_calibration"])
    meta = {k: v for k, v in state.items() if k != "model"}
    return model.to(device).eval(), meta
