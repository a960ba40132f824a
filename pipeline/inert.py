"""Settings that have no effect under the others: named in one warning line when a stage starts.

``params.yaml`` writes every key out (nothing silently takes a code default), so it also holds keys
that the chosen options ignore: `model.n_kpt` under `model.keypoints: dense`, the Blender settings
under `render.backend: pyrender`. Whoever reads the file should not think they matter, so each
stage says which of its sections' keys are inert, and why.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

from pipeline.params import Params


@dataclass(frozen=True)
class Rule:
    when: Callable[[Params], bool]
    because: str  # the setting that makes the keys inert
    keys: tuple[str, ...]


RULES = (
    Rule(lambda p: p.model.keypoints == "dense", "model.keypoints=dense",
         ("model.n_kpt", "model.keypoint_depth", "model.keypoint_heads", "model.keypoint_tau")),
    Rule(lambda p: p.model.keypoints == "random", "model.keypoints=random",
         ("model.keypoint_depth", "model.keypoint_heads", "model.keypoint_tau")),
    Rule(lambda p: p.model.interaction_depth == 0, "model.interaction_depth=0", ("model.interaction_heads",)),
    Rule(lambda p: p.loss.rec_weight == 0, "loss.rec_weight=0",
         ("model.decoder_dim", "model.splat_sigma", "loss.rec_pixel_weight", "loss.rec_perceptual_weight",
          "loss.vgg_weights")),
    Rule(lambda p: p.model.regression != "correspondence", "model.regression is not correspondence",
         ("model.points", "model.confidence", "model.svd_gradient_floor", "model.svd_centre")),
    Rule(lambda p: p.model.regression == "correspondence" and p.model.points == "ray", "model.points=ray",
         ("model.match_tau", "model.svd_centre", "model.triangulate_iters", "model.triangulate_prior",
          "model.triangulate_train", "loss.geometry_weight", "loss.match_weight", "loss.match_radius")),
    Rule(lambda p: p.model.match_grid == 0, "model.match_grid=0", ("model.fine_depth", "model.cell_position")),
    Rule(lambda p: p.model.points == "match" and p.model.triangulate_iters == 0 and not p.model.triangulate_train,
         "model.triangulate_iters=0 and triangulate_train=false", ("model.triangulate_prior",)),
    Rule(lambda p: not p.model.confidence, "model.confidence=false", ("loss.alpha",)),
    Rule(lambda p: p.train.schedule != "step", "train.schedule is not step", ("train.step_epochs", "train.step_gamma")),
    Rule(lambda p: p.model.mask_input, "model.mask_input=true: the network never sees a pasted background",
         ("train.augment_background_p",)),
    Rule(lambda p: p.train.augment_residual_turn_p == 0, "train.augment_residual_turn_p=0",
         ("train.augment_residual_turn_deg",)),
    Rule(lambda p: p.render.backend != "blender", "render.backend is not blender",
         ("render.blender.engine", "render.blender.samples", "render.blender.denoise", "render.blender.max_bounces",
          "render.blender.threads", "render.blender.device")),
    Rule(lambda p: p.render.backend == "blender" and p.render.blender.engine == "workbench",
         "render.blender.engine=workbench",
         ("render.blender.samples", "render.blender.denoise", "render.blender.max_bounces", "render.blender.device")),
    Rule(lambda p: p.render.backend == "blender", "render.backend=blender", ("render.gloss_p",)),
    Rule(lambda p: p.render.executor != "ray", "render.executor is not ray",
         ("render.ray_address", "render.ray_cpus_per_task", "render.ray_gpus_per_task", "render.ray_max_retries")),
    Rule(lambda p: p.evaluate.linemod.root is None, "evaluate.linemod.root is null",
         tuple(f"evaluate.linemod.{k}" for k in ("split", "objects", "pairs_per_object", "max_pair_angle_deg", "seed",
                                                 "background"))),
    Rule(lambda p: p.evaluate.co3d.root is None, "evaluate.co3d.root is null",
         tuple(f"evaluate.co3d.{k}" for k in ("categories", "pairs_per_sequence", "sequences_per_category", "seed",
                                              "background"))),
)


def inert_keys(params: Params, sections: tuple[str, ...]) -> dict[str, str]:
    """{key: the setting that makes it inert} for the keys of ``sections`` (top-level names)."""
    out: dict[str, str] = {}
    for rule in RULES:
        if rule.when(params):
            for key in rule.keys:
                if key.split(".")[0] in sections:
                    out.setdefault(key, rule.because)
    return out


def warn_inert(params: Params, sections: tuple[str, ...], log: logging.Logger) -> dict[str, str]:
    """One warning line naming the stage's inert keys (nothing when there are none)."""
    inert = inert_keys(params, sections)
    if inert:
        by_reason: dict[str, list[str]] = {}
        for key, because in inert.items():
            by_reason.setdefault(because, []).append(key)
        log.warning("params with no effect here: %s", "; ".join(
            f"{', '.join(keys)} ({because})" for because, keys in by_reason.items()))
    return inert
