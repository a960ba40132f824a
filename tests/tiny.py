"""The tiny model every fast test trains or runs: one place, every value it relies on spelled out.

ModelConfig's defaults are params.yaml's (the CPU pipeline); the tiny model instead keeps the
paper's structure (learned keypoints, ray points, linear patches, RGB alone, no canonical turn) at the
smallest sizes, and its loss has no depth-supervised terms (the fast tests pack no depth).
"""
from __future__ import annotations

from dataclasses import replace

from pipeline.config import to_mapping
from sacpose.config import LossConfig, ModelConfig

# The sizes: what the pipeline tests put over params.yaml's model (its structure at the smallest size).
TINY_SIZES = dict(image_size=32, embed_dim=32, depth=1, num_heads=2, interaction_depth=1, interaction_heads=2,
                  n_kpt=8, keypoint_depth=1, keypoint_heads=2, correspondence_depth=1, correspondence_heads=2,
                  decoder_dim=16)
TINY_MODEL = ModelConfig(**TINY_SIZES, patch_embed="linear", canonical_inplane=False, mask_input=False, keypoints="learned",
                         points="ray", keypoint_encoder=True, match_grid=0,
                         test_time_views="given")
TINY_LOSS = LossConfig(geometry_weight=0.0, match_weight=0.0, rec_weight=1.0)  # the paper's L_rec, so its decoder too


def tiny_params_sections(**model_overrides) -> dict:
    """The ``model:`` and ``loss:`` sections of a params file for the tiny model."""
    return {"model": to_mapping(replace(TINY_MODEL, **model_overrides)), "loss": to_mapping(TINY_LOSS)}
