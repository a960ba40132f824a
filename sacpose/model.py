"""SAC-Pose: relative rotation of an unseen object from a query and a reference image.

    images -> ViT backbone -> feature interaction -> mask head (F' = F (.) M)
           -> keypoint extraction -> [reconstruction decoder]
           -> correspondence estimation (query keypoints attend to reference keypoints)
           -> [match_cells: cells of the conv stem's finer map carry the keypoint features and attend
               to the reference cells: model.match_grid, model.fine_depth]
           -> heads (x^Q, x^R, c) -> wSVD -> dR (maps query-camera to reference-camera coordinates)
              [points=match: x^R a dual-softmax match; dR re-solved on triangulated depths:
               model.triangulate_iters]

Batch layout: both images of a pair go through the shared network stacked on the batch axis,
query images first. Outputs on image-side tensors are (2B, ...) = [query images; reference
images]. Direction-wise outputs (dR, points, confidence) are (B, ...) for the query acting as
query, or (2B, ...) = [query as query; reference as query] with `symmetric=True` (training).
"""

from __future__ import annotations

import logging
import torch
import torch.nn as nn

from .backbone import ViTBackbone, load_croco_weights
from .config import LossConfig, ModelConfig
from .correspondence import CorrespondenceEstimator
from .confidence import Calibration, answer_spread_deg, match_evidence
from .decoder import ReconstructionDecoder
from .fine_grid import FineGrid, cell_mask
from .geometry import chordal_mean, mirror_rotation
from .heads import build_pose_head
from .interaction import FeatureInteraction, swap_pair
from .keypoints import build_keypoint_extractor
from .losses import total_loss
from .mask_head import MaskHead
from .perceptual import build_perceptual
from .preprocess import image_to_float, mask_to_float
from .rope import positions_to_uv

log = logging.getLogger(__name__)


class SACPose(nn.Module):
    def __init__(self, cfg: ModelConfig = ModelConfig(), loss: LossConfig = LossConfig()):
        super().__init__()
        self.cfg, self.loss_cfg = cfg, loss
        self.calibration: Calibration | None = None  # the answers' evidence -> P(error < 30 deg); set after training
        if loss.geometry_weight > 0 and (cfg.points == "ray" or cfg.regression != "correspondence"
                                         or cfg.keypoints == "random"):
            raise ValueError("loss.geometry_weight > 0 needs model.points=match, model.regression=correspondence "
                             f"and learned or dense keypoints (got points={cfg.points}, regression={cfg.regression}, "
                             f"keypoints={cfg.keypoints})")
        self.backbone = ViTBackbone(cfg)
        self.interaction = FeatureInteraction(cfg)
        self.mask_head = MaskHead(cfg)
        self.keypoints = build_keypoint_extractor(cfg)
        # no decoder when L_rec is off: no parameters without gradients (DDP refuses them)
        self.decoder = ReconstructionDecoder(cfg) if loss.rec_weight > 0 else None
        self.correspondence = CorrespondenceEstimator(cfg)
        self.fine = FineGrid(cfg, self.backbone.stem_width(cfg.match_grid)) if cfg.match_grid else None
        self.pose_head = build_pose_head(cfg)
        self.perceptual = build_perceptual(loss)  # None unless loss.vgg_weights is set
        grid_uv = positions_to_uv(self.backbone.pos, cfg.grid_size, cfg.grid_size)
        self.register_buffer("grid_uv", grid_uv, persistent=False)  # (N, 2) patch centres (u, v)
        if cfg.backbone_weights:
            load_croco_weights(self.backbone, cfg.backbone_weights)
        else:
            log.info("backbone randomly initialised (model.backbone_weights not set)")

    def forward(self, query_img: torch.Tensor, ref_img: torch.Tensor, symmetric: bool = False,
                reconstruct: bool = True) -> dict[str, torch.Tensor]:
        """query_img, ref_img (B, 3, S, S) RGB in [0, 1] (or uint8 0..255) -> dict of outputs (layout: module doc).

        mask_logits (2B, 1, S, S); keypoints (2B, K, 2) as (u, v) in [0, 1]; heatmap (2B, K, N)
        (learned keypoints); recon (2B, 3, S, S) if reconstruct and loss.rec_weight > 0; dR (D, 3, 3); for
        regression=correspondence also points_query, points_ref (D, P, 3), confidence (D, P), depth (D, P)
        with P = K, or match_grid^2 cells; D = 2B if symmetric else B.
        """
        B = query_img.shape[0]  # directions solved: D = 2B when symmetric, else B (the query image as query)
        images = torch.cat([image_to_float(query_img), image_to_float(ref_img)], dim=0)  # (2B, 3, S, S)
        pos = self.backbone.pos  # (N, 2) token grid positions
        x, stem_map = self.backbone(images, self.cfg.match_grid)  # (2B, N, C), (2B, Cs, g, g) or None
        x = self.interaction(x, pos)  # (2B, N, C) feature interaction
        mask_logits, patch_mask = self.mask_head(x, pos)  # (2B, 1, S, S), (2B, N, 1)
        x = x * patch_mask  # F' = F (.) M, each image with its own mask
        kp = self.keypoints(x, self.grid_uv, patch_mask[..., 0])  # uv (2B, K, 2), features (2B, K, C)
        out = {"mask_logits": mask_logits, "keypoints": kp.uv}
        if kp.heatmap is not None:
            out["heatmap"] = kp.heatmap  # (2B, K, N)
        if reconstruct and self.decoder is not None:
            out["recon"] = self.decoder(kp.uv, kp.features, self.grid_uv)  # (2B, 3, S, S)
        # direction d: image d's keypoints (the query) attend to its partner's (the reference)
        f_q, uv_q, f_r, uv_r = kp.features, kp.uv, swap_pair(kp.features), swap_pair(kp.uv)  # (2B, K, C | 2)
        if not symmetric:  # (not sliced when symmetric: a no-op slice would reorder the gradient sums)
            f_q, uv_q, f_r, uv_r = f_q[:B], uv_q[:B], f_r[:B], uv_r[:B]  # (B, K, C | 2)
        f_hat = self.correspondence(f_q, uv_q, f_r, uv_r)  # (D, K, C)
        head_in = (f_hat, uv_q, kp.features, kp.uv)  # the query as refined, its uv; each image's own, uv
        if self.fine is not None:  # the same on the conv stem's finer cells (model.match_grid)
            head_in = self.match_cells(f_hat, kp.features, stem_map, mask_logits)
        out.update(self.pose_head(*head_in))  # heads (x^Q, x^R, c) -> wSVD -> dR (D, 3, 3), points, confidence
        return out

    def match_cells(self, f_hat: torch.Tensor, tokens: torch.Tensor, stem_map: torch.Tensor,
                    mask_logits: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The CPU default's finer correspondences (``model.match_grid``, sacpose/fine_grid.py): the pose
        head matches, lifts and solves over the cells of the conv stem's finer map instead of the tokens.

        f_hat (D, N, C) the refined query tokens; tokens (2B, N, C) each image's own (dense keypoints);
        stem_map (2B, Cs, g, g); mask_logits (2B, 1, S, S) -> the query cells as refined (D, M, C), their
        uv (D, M, 2), each image's own cells (2B, M, C) and their uv (2B, M, 2); M = g^2.
        """
        D = f_hat.shape[0]
        stem_map = stem_map * cell_mask(mask_logits, self.cfg.match_grid)  # (2B, Cs, g, g) the object's cells
        local = self.fine.local(stem_map)  # (2B, M, H) each cell's own share of the cell MLP
        cells = self.fine(local, tokens)  # (2B, M, C) each image's cells with their token's context
        uv = self.fine.uv.expand(len(cells), -1, -1)  # (2B, M, 2)
        query = self.fine(local[:D], f_hat)  # (D, M, C) the query cells with what the correspondence found
        query = self.fine.refine(query, swap_pair(cells)[:D])  # (D, M, C) attend to the reference cells (fine_depth)
        return query, uv[:D], cells, uv

    @torch.no_grad()
    def estimate(self, query_img: torch.Tensor, ref_img: torch.Tensor, views: str | None = None
                 ) -> dict[str, torch.Tensor]:
        """(B, 3, S, S) x 2 -> dR (B, 3, 3) and, where the model has one, mean keypoint confidence (B,):
        the chordal mean of the answers of ``views`` (default ``model.test_time_views``; one when "given").
        The evidence the calibrated confidence reads (sacpose/confidence.py), each (B,): spread_deg with
        several answers; fit_residual and match_peak, averaged over the answers, with the matching head."""
        views = self.cfg.test_time_views if views is None else views
        if views not in ("given", "swap", "mirror_swap"):
            raise ValueError(f"test-time views {views!r}: expected given, swap or mirror_swap")
        B = query_img.shape[0]
        passes = [(query_img, ref_img, False)] + ([(query_img.flip(-1), ref_img.flip(-1), True)]
                                                   if views == "mirror_swap" else [])
        rotations, confidences, evidence = [], [], []
        for query, ref, mirrored in passes:
            out = self(query, ref, symmetric=views != "given", reconstruct=False)
            dR = out["dR"]  # (B, 3, 3), or (2B, 3, 3) = [query as query; reference as query]
            if views != "given":
                dR = torch.stack([dR[:B], dR[B:].mT])  # (2, B, 3, 3): the reference's answer inverted
            dR = dR.reshape(-1, B, 3, 3)
            if mirrored:  # the mirrored scene's rotation is F dR F, F = diag(-1, 1, 1)
                dR = mirror_rotation(dR)
            rotations.append(dR)
            if "confidence" in out:
                confidences.append(out["confidence"].mean(-1).reshape(-1, B))
            if "match_log_prob" in out:  # the matching head: how well the matches fit one rotation
                found = match_evidence(out["points_query"], out["points_ref"], out["confidence"], out["dR"],
                                       out["match_log_prob"])
                evidence.append({k: v.reshape(-1, B) for k, v in found.items()})  # each (answers, B)
        rotations = torch.cat(rotations)  # (V, B, 3, 3)
        result = {"dR": rotations[0] if len(rotations) == 1 else chordal_mean(rotations)}
        if len(rotations) > 1:  # how far the answers scatter: what the calibrated confidence reads
            result["spread_deg"] = answer_spread_deg(rotations, result["dR"])  # (B,)
        if confidences:
            result["confidence"] = torch.cat(confidences).mean(0)  # (B,)
        for name in evidence[0] if evidence else ():
            result[name] = torch.cat([e[name] for e in evidence]).mean(0)  # (B,) over the answers
        return result

    @torch.no_grad()
    def predict_rotation(self, query_img: torch.Tensor, ref_img: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) x 2 -> dR (B, 3, 3) mapping query-camera to reference-camera coordinates."""
        return self.estimate(query_img, ref_img)["dR"]

    def inputs(self, images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
        """What the network reads: (B, 3, S, S) images and (B, 1, S, S) {0, 1} masks -> float (B, 3 or 4, S, S).

        With ``model.mask_input`` the RGB outside the mask is zeroed and the mask is a fourth channel: the crop
        and the canonical turn read the object mask already, and a pasted background then never reaches the
        network (a black object on the zeroed background keeps its outline in the fourth channel)."""
        images = image_to_float(images)
        if not self.cfg.mask_input:
            return images
        masks = mask_to_float(masks, images)
        return torch.cat([images * masks, masks], dim=1)

    def compute_losses(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Training step: both images act as query (``loss.both_directions``; else the query only).
        Returns "loss" and logged terms.

        batch: query, ref (B, 3, S, S) in [0, 1] or uint8; query_mask, ref_mask (B, 1, S, S) in {0, 1};
        dR (B, 3, 3) = R_ref @ R_query^T; optional query_points, ref_points (B, N, 3) and their
        weights (B, N) per patch (loader ``points_grid``) for L_geo.
        """
        images = image_to_float(torch.cat([batch["query"], batch["ref"]], dim=0))  # (2B, 3, S, S)
        B = batch["query"].shape[0]
        masks = mask_to_float(torch.cat([batch["query_mask"], batch["ref_mask"]], dim=0), images)  # (2B, 1, S, S)
        inputs = self.inputs(images, masks)  # (2B, 3 or 4, S, S)
        out = self(inputs[:B], inputs[B:], symmetric=self.loss_cfg.both_directions)
        dR_gt = torch.cat([batch["dR"], batch["dR"].mT], dim=0)  # (2B, 3, 3): ref as query inverts dR
        surface = None
        if "query_points" in batch:
            surface = (torch.cat([batch["query_points"], batch["ref_points"]], dim=0).to(images),
                       torch.cat([batch["query_points_weight"], batch["ref_points_weight"]], dim=0).to(images))
        return total_loss(out, images, masks, dR_gt, self.loss_cfg, self.perceptual, surface)

    @property
    def needs_surface_points(self) -> bool:
        """Whether training batches must carry per-patch surface points (loader ``points_grid``)."""
        return self.loss_cfg.geometry_weight > 0

