"""Training losses (paper eq. 5, 8, 12-13, 17-18; weights from LossConfig).

L = rec_weight (L_rec(q) + L_rec(r)) + mask_weight L_mask + rot_weight L_rot + pts_weight L_pts
    + geometry_weight L_geo + match_weight L_match
- L_pts = mean_i(c_i e_i - alpha log c_i), e_i = 1/2 (||x^R - sg(t)||^2 + ||sg(x^R) - t||^2),
  t = dR_gt x^Q: the first term trains the reference point, the second the query point (depth).
- L_rot = ||6D(dR) - 6D(dR_gt)||_1 (sum over the 6 numbers, mean over the batch).
- L_mask = BCE(M_q, M_q^gt) + BCE(M_r, M_r^gt) (per-pixel BCE on logits, mean per image side).
- L_rec(image) = rec_pixel_weight * masked MSE + rec_perceptual_weight * VGG19 distance of the
  masked images (the foreground is what is reconstructed).
- L_geo (not in the paper; model.points=match): x^Q and x^R against the surface points the
  renderer's depth gives for free (``geometry_loss``); L_match (model.points=match): NLL of the
  dual-softmax match probabilities at the reference keypoint each query keypoint's surface point
  lands on.
With symmetric training every direction-wise tensor is stacked [query-as-query; ref-as-query]
and L_rot, L_pts are means over both directions.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import LossConfig
from .geometry import angular_error_deg, matrix_to_rotation_6d


def points_loss(points_ref: torch.Tensor, points_query: torch.Tensor, dR_gt: torch.Tensor,
                conf: torch.Tensor, alpha: float) -> torch.Tensor:
    """points (B, K, 3), dR_gt (B, 3, 3), conf (B, K) in (0, 1] -> scalar L_pts."""
    target = points_query @ dR_gt.mT  # (B, K, 3): rows x_gt^R = dR_gt x^Q
    e = 0.5 * ((points_ref - target.detach()).square().sum(-1)
               + (points_ref.detach() - target).square().sum(-1))  # (B, K)
    return (conf * e - alpha * torch.log(conf.clamp_min(1e-12))).mean()


def geometry_loss(points_query: torch.Tensor, points_ref: torch.Tensor, target_query: torch.Tensor,
                  weight: torch.Tensor, dR_gt: torch.Tensor) -> torch.Tensor:
    """L_geo: x^Q against the rendered surface point t^Q, x^R against dR_gt t^Q (mean squared distance).

    points, targets (D, K, 3) in each direction's query-camera axes about the object's centre,
    weight (D, K) >= 0 (keypoints on the background weigh 0), dR_gt (D, 3, 3).
    """
    target_ref = target_query @ dR_gt.mT  # (D, K, 3) the same surface points in reference axes
    e = (points_query - target_query).square().sum(-1) + (points_ref - target_ref).square().sum(-1)  # (D, K)
    return (weight * e).sum() / weight.sum().clamp_min(1e-6)


def match_targets(target_query: torch.Tensor, weight_query: torch.Tensor, target_ref: torch.Tensor,
                  weight_ref: torch.Tensor, dR_gt: torch.Tensor, radius: float) -> torch.Tensor:
    """Index of the reference keypoint each query keypoint sees (D, K) int64, -1 where none does.

    A query keypoint's surface point moved to the reference camera (dR_gt t^Q) matches the nearest
    reference keypoint on the object if it lies within ``radius`` (world units) of its surface point.
    """
    moved = target_query @ dR_gt.mT  # (D, K, 3)
    dist = torch.cdist(moved, target_ref)  # (D, K, K')
    dist = dist.masked_fill(weight_ref[:, None, :] <= 0, float("inf"))
    best, index = dist.min(dim=-1)  # (D, K)
    return torch.where((best < radius) & (weight_query > 0), index, torch.full_like(index, -1))


def match_loss(log_prob: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """NLL of match log probabilities (D, K, K') (the dual softmax) at the reference indices (D, K)
    (-1 = no match), over the query keypoints that have a match; 0 when none has."""
    if not (targets >= 0).any():
        return log_prob.new_zeros(())
    return F.nll_loss(log_prob.flatten(0, 1), targets.flatten(), ignore_index=-1)


def rotation_loss(dR: torch.Tensor, dR_gt: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3), (B, 3, 3) -> scalar L1 distance of the 6D representations."""
    return (matrix_to_rotation_6d(dR) - matrix_to_rotation_6d(dR_gt)).abs().sum(-1).mean()


def mask_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """logits, target (B, 1, S, S) -> scalar mean BCE."""
    return F.binary_cross_entropy_with_logits(logits, target)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """pred, target (B, 3, S, S), mask (B, 1, S, S) -> mean squared error over foreground pixels."""
    err = (pred - target).square() * mask  # (B, 3, S, S)
    return err.sum() / (3.0 * mask.sum() + 1e-6)


def reconstruction_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, cfg: LossConfig,
                        perceptual: Optional[nn.Module] = None) -> torch.Tensor:
    """L_rec of one image side: (B, 3, S, S) reconstructions vs images, (B, 1, S, S) masks."""
    loss = cfg.rec_pixel_weight * masked_mse(pred, target, mask)
    if perceptual is not None:
        loss = loss + cfg.rec_perceptual_weight * perceptual(pred * mask, target * mask)
    return loss


def keypoint_targets(patch_values: torch.Tensor, heatmap: Optional[torch.Tensor]) -> torch.Tensor:
    """Per-patch values (D, N, ...) at the keypoints: heatmap-weighted (learned, (D, K, N)) or as is (dense)."""
    if heatmap is None:
        return patch_values
    return torch.einsum("dkn,dn...->dk...", heatmap, patch_values)


def total_loss(out: dict[str, torch.Tensor], images: torch.Tensor, masks: torch.Tensor,
               dR_gt: torch.Tensor, cfg: LossConfig, perceptual: Optional[nn.Module] = None,
               surface: Optional[tuple[torch.Tensor, torch.Tensor]] = None) -> dict[str, torch.Tensor]:
    """Every loss term of a training forward.

    out: SACPose outputs with image-side tensors stacked (2B, ...) [query; ref] and direction-wise
    tensors stacked (D, ...): D = 2B [query-as-query; ref-as-query] for a symmetric forward, D = B
    [query-as-query] for the query alone (``loss.both_directions`` false); images (2B, 3, S, S), masks
    (2B, 1, S, S), dR_gt (2B, 3, 3) = [R_ref R_q^T; R_q R_ref^T]; surface = (per-patch surface points
    (2B, N, 3), weights (2B, N)) of [query; ref] for L_geo and L_match (None: neither).
    Returns the weighted total "loss", the unweighted terms and "rot_error_deg" (no grad,
    query-as-query direction).
    """
    B = images.shape[0] // 2
    D = out["dR"].shape[0]  # directions solved: 2B, or B (the query alone)
    dR_gt = dR_gt[:D]
    zero = images.new_zeros(())
    rec = zero
    if "recon" in out:
        rec = sum(reconstruction_loss(out["recon"][s], images[s], masks[s], cfg, perceptual)
                  for s in (slice(0, B), slice(B, None)))
    mask = mask_loss(out["mask_logits"][:B], masks[:B]) + mask_loss(out["mask_logits"][B:], masks[B:])
    rot = rotation_loss(out["dR"], dR_gt)
    pts = zero
    if "points_ref" in out:
        pts = points_loss(out["points_ref"], out["points_query"], dR_gt, out["confidence"], cfg.alpha)
    geo = match = zero
    if surface is not None and cfg.geometry_weight > 0:
        heatmap = out.get("heatmap")
        target = keypoint_targets(surface[0], heatmap)  # (2B, K, 3) image side [q; r]
        weight = keypoint_targets(surface[1], heatmap)  # (2B, K)
        # each direction's partner image: [r; q]; then the first D, as the directions
        partner, partner_weight = target.roll(B, dims=0)[:D], weight.roll(B, dims=0)[:D]
        target, weight = target[:D], weight[:D]  # (D, K, 3), (D, K)
        geo = geometry_loss(out["points_query"], out["points_ref"], target, weight, dR_gt)
        if "match_log_prob" in out and cfg.match_weight > 0:
            targets = match_targets(target, weight, partner, partner_weight, dR_gt, cfg.match_radius)
            match = match_loss(out["match_log_prob"], targets)
    loss = (cfg.rec_weight * rec + cfg.mask_weight * mask + cfg.rot_weight * rot + cfg.pts_weight * pts
            + cfg.geometry_weight * geo + cfg.match_weight * match)
    with torch.no_grad():
        err = angular_error_deg(out["dR"][:B], dR_gt[:B]).mean()
    return {"loss": loss, "rec": rec.detach(), "mask": mask.detach(), "rot": rot.detach(),
            "pts": pts.detach(), "geo": geo.detach(), "match": match.detach(), "rot_error_deg": err}
