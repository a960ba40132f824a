"""Typed configuration of the SAC-Pose model and its losses.

Two frozen dataclasses, `ModelConfig` and `LossConfig`; every field has a default and its
numeric bounds in `metadata` (checked by the pipeline's generic params validator). Cross-field
invariants are checked here in `__post_init__`.

The defaults are the values of ``params.yaml`` (the pipeline's one place of every setting;
``tests/test_params.py`` fails when the two differ), so a library user's ``SACPose()`` is the
model ``make repro`` trains. Presets are data over one builder (timm style): `PRESETS[name]`
holds the fields a preset changes and `model_preset(name, **overrides)` builds the config.
`default` (small enough to train on 2 CPU cores) changes nothing; `croco_vitb` has the shapes of
CroCo v2 ViT-B/16 (768 dim, 12 layers, 12 heads, 224 px, linear patches), the backbone the
paper fine-tunes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal, Optional


def _f(default, lo=None, hi=None, help: str = ""):
    """A dataclass field with bounds and help text in its metadata."""
    meta = {"help": help}
    if lo is not None:
        meta["min"] = lo
    if hi is not None:
        meta["max"] = hi
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ModelConfig:
    # --- backbone (ViT, patch 16, 2D RoPE) -------------------------------------------------
    image_size: int = _f(64, 32, 1024, "square input size in pixels (multiple of patch_size)")
    patch_size: int = _f(16, 4, 32, "ViT patch size (power of two: the decoder upsamples by it)")
    canonical_inplane: bool = _f(
        True, help="turn each input to its canonical in-plane pose (its mean shading gradient pointing down) first; "
                    "folded into dR, unfolded from the prediction")
    mask_input: bool = _f(
        True, help="the network reads the object mask: RGB outside it zeroed, the mask a fourth channel; false: RGB as given")
    patch_embed: Literal["linear", "conv"] = _f(
        "conv", help="patch embedding: one linear p x p projection (ViT, CroCo) | a stride-2 conv stem")
    embed_dim: int = _f(128, 16, 2048, "token width C, shared by all modules")
    depth: int = _f(2, 1, 48, "backbone transformer blocks")
    num_heads: int = _f(4, 1, 32, "backbone attention heads")
    mlp_ratio: float = _f(4.0, 1.0, 8.0, "hidden width of every MLP / embed_dim")
    rope_base: float = _f(100.0, 1.0, 1e5, "RoPE frequency base (CroCo v2 uses RoPE100)")
    backbone_weights: Optional[str] = _f(None, help="local CroCo checkpoint for the backbone; None = random init")
    # --- feature interaction (self-attn, cross-attn, MLP; shared by both images) -----------
    interaction_depth: int = _f(0, 0, 12, "feature interaction blocks L")
    interaction_heads: int = _f(4, 1, 32, "feature interaction attention heads")
    # --- structure-aware keypoint extraction ----------------------------------------------
    keypoints: Literal["learned", "dense", "random"] = _f(
        "dense", help="learned queries (paper) | every patch (ablation 'dense') | random points (ablation)")
    n_kpt: int = _f(48, 1, 1024, "number of keypoints N_kpt (ignored for keypoints=dense)")
    keypoint_depth: int = _f(4, 1, 12, "keypoint blocks (cross-attn to patches, self-attn, FFN)")
    keypoint_heads: int = _f(4, 1, 32, "keypoint attention heads")
    keypoint_tau: float = _f(0.1, 1e-3, 10.0, "temperature of the cosine-similarity heatmap softmax")
    # --- reconstruction decoder f(X, F) ----------------------------------------------------
    splat_sigma: float = _f(0.15, 1e-3, 1.0, "Gaussian splat sigma in [0, 1] image units")
    decoder_dim: int = _f(64, 8, 1024, "channels of the first upsampling stage (halved per stage, min 16)")
    # --- structure-aware correspondence estimation ----------------------------------------
    correspondence_depth: int = _f(1, 1, 12, "correspondence blocks (RoPE self-attn, RoPE cross-attn, MLP)")
    correspondence_heads: int = _f(4, 1, 32, "correspondence attention heads")
    self_attention: bool = _f(True, help="self-attention among query keypoints (ablation 'w/o Self')")
    cross_attention: bool = _f(True, help="cross-attention to reference keypoints (ablation 'w/o Cross')")
    keypoint_encoder: bool = _f(
        True, help="add an MLP embedding of each keypoint's (u, v) to its feature before correspondence")
    # --- heads and pose --------------------------------------------------------------------
    regression: Literal["correspondence", "dense", "global"] = _f(
        "correspondence",
        help="3D correspondences + wSVD (paper) | mean of per-keypoint 6D rotations | 6D from pooled feature")
    confidence: bool = _f(True, help="predict per-keypoint confidence c (False: c = 1, ablation)")
    # Floor of the singular-value sums in the wSVD backward (H has unit norm; the forward value is
    # unchanged). With ray points in a narrow cone H is nearly rank one and the in-plane term
    # 1/(s2 + s3) explodes: at 1e-6, L_rot's gradient norm at initialisation was 70.9 against the
    # mask loss's 8.8; at 0.05 it is 12.6 (docs/probes.md).
    svd_gradient_floor: float = _f(0.05, 1e-12, 1.0, "floor of the singular-value sums in the wSVD gradient")
    svd_centre: bool = _f(True, help="wSVD about the weighted centroids of the two point sets (Kabsch with a "
                                      "translation), not about the origin (model.points=match)")
    points: Literal["ray", "match"] = _f(
        "match", help="3D keypoints of the correspondence head: ray = normalise([x, y, pseudo-depth]) (paper) | "
                    "match = x^R a soft match (row x column softmax, LoFTR) among the reference keypoints' own "
                    "object-centred points")
    match_grid: int = _f(8, 0, 512, "cells per side of the correspondence grid on the conv stem's finer map; "
                                  "0 = the token grid (sacpose/fine_grid.py)")
    fine_depth: int = _f(2, 0, 8, "blocks of RoPE self-attention among the query cells and cross-attention to the "
                                  "reference cells, before matching (model.match_grid; LoFTR's fine level)")
    cross_rope: bool = _f(True, help="RoPE on both sides of every cross-attention between the two images (interaction, "
                                     "correspondence, fine cells); False: those attend without positions")
    cell_position: bool = _f(True, help="a sinusoidal code of each cell's (u, v) in its feature (model.match_grid); "
                                        "False: cells match by appearance and context alone (the lift keeps its own code)")
    match_tau: float = _f(0.05, 1e-3, 10.0, "temperature of the cosine match logits (model.points=match)")
    pe_freqs: int = _f(6, 0, 16, "sinusoidal frequencies of PE(x^Q) fed to the reference-point MLP")
    test_time_views: Literal["given", "swap", "mirror_swap"] = _f(
        "mirror_swap", help="inference: the pair as given | also the reference as query, inverted (one pass in both "
                      "directions, 1.1x) | also both mirrored left-right, unmirrored by F dR F (2.2x): the chordal "
                      "mean of the answers")
    triangulate_iters: int = _f(
        2, 0, 10, "model.points=match, inference: rounds of re-estimating both sides' depths (z) from dR by two-view "
                  "triangulation (sacpose.geometry.triangulate_depths) and solving dR again; 0 = the wSVD alone; "
                  "ignored by other pose heads")
    triangulate_prior: float = _f(0.1, 1e-6, 1e3, "weight of the monocular depths against the triangulation "
                                                  "(model.triangulate_iters)")
    triangulate_train: bool = _f(True, help="training too: L_rot on the triangulated dR (the solver inference uses), "
                                             "so the depths are trained towards what the other view implies")

    def __post_init__(self):
        if self.image_size % self.patch_size:
            raise ValueError(f"model.image_size={self.image_size} must be a multiple of "
                             f"model.patch_size={self.patch_size}")
        if self.patch_size & (self.patch_size - 1):
            raise ValueError(f"model.patch_size={self.patch_size} must be a power of two")
        if self.backbone_weights and self.patch_embed != "linear":
            raise ValueError("model.patch_embed must be 'linear' with model.backbone_weights: "
                             "CroCo checkpoints hold a linear patch projection")
        if self.mask_input and self.backbone_weights:
            raise ValueError("model.mask_input needs no model.backbone_weights: CroCo's patch projection reads RGB "
                             "alone, not the mask channel")
        stages = self.stem_sizes
        if self.match_grid:
            if self.patch_embed != "conv" or self.match_grid not in stages or self.points != "match":
                raise ValueError(f"model.match_grid={self.match_grid} needs model.patch_embed=conv, model.points=match "
                                 f"and a stem stage of that size: one of {sorted(stages)} at image_size "
                                 f"{self.image_size}, patch_size {self.patch_size}")
        for key in ("num_heads", "interaction_heads", "keypoint_heads", "correspondence_heads"):
            heads = getattr(self, key)
            if self.embed_dim % heads or (self.embed_dim // heads) % 4:
                raise ValueError(f"model.embed_dim={self.embed_dim} / model.{key}={heads} must give a "
                                 f"head dim divisible by 4 (2D RoPE rotates pairs in a y half and an x half)")

    @property
    def stem_sizes(self) -> set[int]:
        """Sides of the conv stem's maps (stride 2 to patch_size / 2): where match cells can live."""
        return {self.image_size >> k for k in range(1, self.patch_size.bit_length() - 1)}

    @property
    def points_grid(self) -> int:
        """Cells per side of the grid the pose head's points live on (and L_geo's targets)."""
        return self.match_grid or self.grid_size

    @property
    def grid_size(self) -> int:
        """Patches per image side."""
        return self.image_size // self.patch_size

    @property
    def num_keypoints(self) -> int:
        """Keypoints actually used: every patch for keypoints=dense, else n_kpt."""
        return self.grid_size ** 2 if self.keypoints == "dense" else self.n_kpt


@dataclass(frozen=True)
class LossConfig:
    """L = rec_weight (L_rec(q) + L_rec(r)) + mask_weight L_mask + rot_weight L_rot + pts_weight L_pts."""
    pts_weight: float = _f(1.0, 0.0, 1e3, "weight of L_pts (3D keypoint loss)")
    rec_weight: float = _f(0.0, 0.0, 1e3, "weight of L_rec (reconstruction, per image); 0 = no decoder pass")
    rot_weight: float = _f(2.0, 0.0, 1e3, "weight of L_rot (L1 on 6D)")
    mask_weight: float = _f(10.0, 0.0, 1e3, "weight of L_mask (BCE); 0 = ablation without mask loss")
    alpha: float = _f(0.3, 0.0, 10.0, "confidence regulariser alpha in c e - alpha log c")
    rec_pixel_weight: float = _f(5.0, 0.0, 1e3, "lambda_1: masked pixel MSE inside L_rec")
    rec_perceptual_weight: float = _f(1.0, 0.0, 1e3, "lambda_2: VGG19 perceptual term inside L_rec")
    vgg_weights: Optional[str] = _f(
        None, help="local VGG19 state dict (torchvision key names); None = no perceptual term")
    geometry_weight: float = _f(
        10.0, 0.0, 1e3, "weight of L_geo: x^Q and x^R against the rendered surface points (model.points=match); 0 = off")
    match_weight: float = _f(10.0, 0.0, 1e3, "weight of L_match: match logits against the rendered correspondences (model.points=match)")
    match_radius: float = _f(0.15, 1e-3, 2.0, "world units within which a moved query surface point matches a reference keypoint")
    both_directions: bool = _f(True, help="training: each image of a pair acts as query (the loss over both directions); "
                                          "false: the query image only, about 0.7x a step on 2 CPU cores")


# Named presets: the fields each one changes from ModelConfig's defaults. The defaults are
# params.yaml's `model:` section (tests/test_params.py holds the two equal), so `default` changes none.
PRESETS: dict[str, dict[str, object]] = {
    "default": {},
    # CroCo v2 ViT-B/16 shapes with the paper's structure (profiles/paper.yaml trains this model,
    # without the keypoint encoder and with the plain SVD gradient: tests/test_params.py)
    "croco_vitb": dict(image_size=224, patch_embed="linear", canonical_inplane=False, mask_input=False, embed_dim=768, depth=12,
                       num_heads=12, interaction_depth=3, interaction_heads=8, keypoints="learned",
                       correspondence_depth=4, correspondence_heads=8, decoder_dim=256, points="ray", match_grid=0,
                       test_time_views="given"),
}


def model_preset(name: str, **overrides) -> ModelConfig:
    """ModelConfig of a named preset, with optional field overrides (unknown fields raise)."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; allowed: {sorted(PRESETS)}")
    return replace(ModelConfig(), **{**PRESETS[name], **overrides})


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of the train stage (the ``train:`` section of params.yaml)."""

    seed: int = field(default=0, metadata={"min": 0})
    epochs: int = field(default=4, metadata={"min": 1, "max": 100_000})
    batch_size: int = field(default=16, metadata={"min": 1, "help": "pairs per step per process"})
    optimizer: Literal["adamw", "adam"] = "adamw"
    lr: float = field(default=1e-3, metadata={"min": 0.0, "max": 1.0})
    weight_decay: float = field(default=0.05, metadata={"min": 0.0, "max": 10.0})
    # cosine: linear warm-up then cosine to 0; step: x step_gamma every step_epochs (the paper's schedule)
    schedule: Literal["cosine", "step", "constant"] = "cosine"
    warmup_steps: int = field(default=100, metadata={"min": 0})
    step_epochs: int = field(default=200, metadata={"min": 1})
    step_gamma: float = field(default=0.1, metadata={"min": 0.0, "max": 1.0})
    grad_clip: float = field(default=1.0, metadata={"min": 0.0, "help": "max gradient norm; 0 = off"})
    workers: int = field(default=0, metadata={"min": 0, "max": 64,
                                              "help": "DataLoader workers; on 2 CPU cores the model, not decoding, is the cost"})
    augment_inplane_p: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0,
                                                            "help": "per image: in-plane turn U[-180, 180], folded into dR"})
    augment_background_p: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0,
                                                               "help": "per image: random background behind the mask"})
    augment_residual_turn_p: float = field(default=0.3, metadata={
        "min": 0.0, "max": 1.0, "help": "per pair: the query turned again after its canonical turn (in-plane residuals to learn)"})
    augment_residual_turn_deg: float = field(default=180.0, metadata={
        "min": 0.0, "max": 180.0, "help": "the residual turn's range U[-deg, deg]"})
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = field(default=False, metadata={"help": "bfloat16 autocast on CUDA"})
    # auto: torch.compile the training step when the run has COMPILE_MIN_STEPS or more steps
    compile: Literal["auto", "always", "never"] = "auto"
    deterministic: bool = field(default=True, metadata={"help": "deterministic torch algorithms"})
    log_every_steps: int = field(default=10, metadata={"min": 1})
    max_steps: int = field(default=0, metadata={"min": 0, "help": "stop after this many steps; 0 = all epochs"})
    val_pairs_per_epoch: int = field(default=1024, metadata={"min": 0, "help": "validation pairs scored after every epoch (evenly spaced); 0 = all; evaluate scores all"})
