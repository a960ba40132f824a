"""Training losses (paper eq. 5, 8, 12-13, 17-18; weights from LossConfig).

L = rec_weight (L_rec(q) + L_rec(r)) + mask_weight L_mask + rot_weight L_rot + pts_weight L_pts
    + geometry_weight L_geo + match_weight L_match
- L_pts = mean_i(c_i e_i - alpha log c_i), e_i = 1/2 (||x^R - sg(t)||^2 + ||sg(x^R) - t||^2),
  t = dR_gt x^Q: the first term trains the reference point, the second the query point (depth).
- L_rot = ||6D(dR) - 6D(dR_gt)||_1 (sum over the 6 numbers, mean over the batch).
- L_mask = BCE(M_q, M_q^gt) + BCE(M_r, M_r^gt) (per-pixel BCE on logits, mean per image side).
- L_rec(image) = rec_pixel_weight * masked MSE + rec_perceptual_weight * VGG19 distance of the
  masked images (the foreground is what is reconstructed).
- L_geo (not in the paper; model.points=object): x^Q and x^R against the surface points the
  renderer's depth gives for free (``geometry_loss``); L_match (model.points=match): cross-entropy
  of the match logits against the reference keypoint each query keypoint's surface point lands on.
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


def soft_match_targets(target_query: torch.Tensor, target_ref: torch.Tensor, weight_ref: torch.Tensor,
                       dR_gt: torch.Tensor, hard: torch.Tensor, sigma: float) -> torch.Tensor:
    """Match distributions (D, K, K') over the reference keypoints: exp(-d^2 / 2 sigma^2) of each
    one's distance d to the moved query surface point, normalised, for the query keypoints that have
    a hard match (``hard`` (D, K) >= 0, :func:`match_targets`); zero rows elsewhere. A near miss on
    the surface then costs less than a far one (the soft x^R averages the same neighbours)."""
    dist = torch.cdist(target_query @ dR_gt.mT, target_ref)  # (D, K, K')
    logits = (-dist.square() / (2.0 * sigma * sigma)).masked_fill(weight_ref[:, None, :] <= 0, float("-inf"))
    return torch.softmax(logits, dim=-1).nan_to_num(0.0) * (hard >= 0)[..., None].to(dist)


def match_loss(logits: torch.Tensor, targets: torch.Tensor, log_prob: torch.Tensor | None = None,
               soft_targets: torch.Tensor | None = None) -> torch.Tensor:
    """Cross-entropy of match logits (D, K, K') against reference indices (D, K) (-1 = no match);
    with ``log_prob`` (D, K, K') (dual softmax) the NLL of those log probabilities instead; with
    ``soft_targets`` (D, K, K') (:func:`soft_match_targets`) the cross-entropy against those
    distributions over the rows that have a match."""
    if not (targets >= 0).any():
        return logits.new_zeros(())
    if soft_targets is not None:
        log_p = log_prob if log_prob is not None else torch.log_softmax(logits, dim=-1)  # (D, K, K')
        rows = targets >= 0  # (D, K)
        return -(soft_targets * log_p.clamp_min(-1e4)).sum(-1)[rows].mean()
    if log_prob is not None:
        return F.nll_loss(log_prob.flatten(0, 1), targets.flatten(), ignore_index=-1)
    return F.cross_entropy(logits.flatten(0, 1), targets.flatten(), ignore_index=-1)


def assignment_loss(log_assign: torch.Tensor, row_targets: torch.Tensor, col_targets: torch.Tensor) -> torch.Tensor:
    """NLL of a dustbin assignment (D, K+1, K'+1) (SuperGlue): each query cell's true reference cell
    (row_targets (D, K), -1 = the dustbin) and each unmatched reference cell's dustbin (col_targets (D, K'))."""
    K, K2 = row_targets.shape[1], col_targets.shape[1]
    rows = torch.where(row_targets >= 0, row_targets, torch.full_like(row_targets, K2))  # (D, K)
    row_nll = -log_assign[:, :K, :].gather(2, rows[..., None])[..., 0]  # (D, K)
    col_nll = -log_assign[:, K, :K2]  # (D, K') unmatched reference cells into the bottom dustbin
    col_unmatched = (col_targets < 0).to(log_assign)
    return (row_nll.sum() + (col_nll * col_unmatched).sum()) / (row_nll.numel() + col_unmatched.sum())


def matchability_loss(confidence_logits: torch.Tensor, logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """BCE of confidence logits (D, K) towards the soft match's probability of the true reference
    cell (no gradient into the match; 0 where the cell has no true match: targets (D, K) = -1)."""
    prob = torch.softmax(logits.detach(), dim=-1).gather(-1, targets.clamp_min(0)[..., None])[..., 0]  # (D, K)
    return F.binary_cross_entropy_with_logits(confidence_logits, torch.where(targets >= 0, prob, torch.zeros_like(prob)))


def pool_surface_points(points: torch.Tensor, weight: torch.Tensor, grid: int, factor: int
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Surface points (D, grid^2, 3) and weights (D, grid^2) of sub-cells -> those of the cells of
    factor x factor sub-cells: the weighted mean point and the mean weight (an object fraction)."""
    D, g = points.shape[0], grid // factor
    w = weight.view(D, g, factor, g, factor)
    total = w.sum(dim=(2, 4))  # (D, g, g)
    sums = (points.view(D, g, factor, g, factor, 3) * w[..., None]).sum(dim=(2, 4))  # (D, g, g, 3)
    pooled = sums / total.clamp_min(1e-6)[..., None]
    return pooled.reshape(D, g * g, 3), (total / factor ** 2).reshape(D, g * g)


def window_targets(targets: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Sub-cell match targets (D, M) (-1 = none) -> their position in each row's window (D, M, W)
    of sub-cell indices, -1 where the true sub-cell lies outside it."""
    hit = window == targets[..., None]  # (D, M, W)
    return torch.where(hit.any(dim=-1), hit.to(torch.uint8).argmax(dim=-1), torch.full_like(targets, -1))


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
               surface: Optional[tuple[torch.Tensor, torch.Tensor]] = None,
               sub_surface: Optional[tuple[torch.Tensor, torch.Tensor]] = None) -> dict[str, torch.Tensor]:
    """Every loss term of a training forward.

    out: SACPose outputs with image-side tensors stacked (2B, ...) [query; ref] and direction-wise
    tensors stacked (D, ...): D = 2B [query-as-query; ref-as-query] for a symmetric forward, D = B
    [query-as-query] for the query alone (``loss.both_directions`` false); images (2B, 3, S, S), masks
    (2B, 1, S, S), dR_gt (2B, 3, 3) = [R_ref R_q^T; R_q R_ref^T]; surface = (per-patch surface points
    (2B, N, 3), weights (2B, N)) of [query; ref] for L_geo (None: no L_geo); sub_surface the same on
    the sub-cells of model.refine_grid, for their L_geo and L_match ("refine_geo", "refine_match").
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
        # a Sinkhorn confidence is trained by the assignment's dustbin, not pushed to 1 by alpha log c
        conf = out["confidence"]
        if "match_log_assign" in out or cfg.matchability_weight > 0:  # the confidence has its own target
            conf = conf.detach()
        pts = points_loss(out["points_ref"], out["points_query"], dR_gt, conf, cfg.alpha)
    geo = match = matchability = zero
    if surface is not None and cfg.geometry_weight > 0:
        heatmap = out.get("heatmap")
        target = keypoint_targets(surface[0], heatmap)  # (2B, K, 3) image side [q; r]
        weight = keypoint_targets(surface[1], heatmap)  # (2B, K)
        # each direction's partner image: [r; q]; then the first D, as the directions
        partner, partner_weight = target.roll(B, dims=0)[:D], weight.roll(B, dims=0)[:D]
        target, weight = target[:D], weight[:D]  # (D, K, 3), (D, K)
        geo = geometry_loss(out["points_query"], out["points_ref"], target, weight, dR_gt)
        if "match_logits" in out and cfg.match_weight > 0:
            targets = match_targets(target, weight, partner, partner_weight, dR_gt, cfg.match_radius)
            if "match_log_assign" in out:  # the reference cells no query cell sees belong in the dustbin too
                seen_by = match_targets(partner, partner_weight, target, weight, dR_gt.mT, cfg.match_radius)
                match = assignment_loss(out["match_log_assign"], targets, seen_by)
            else:
                soft = (soft_match_targets(target, partner, partner_weight, dR_gt, targets, cfg.match_sigma)
                        if cfg.match_sigma > 0 else None)
                match = match_loss(out["match_logits"], targets, out.get("match_log_prob"), soft)
                if cfg.matchability_weight > 0 and "confidence_logits" in out:
                    matchability = matchability_loss(out["confidence_logits"], out["match_logits"], targets)
    refine_geo = refine_match = zero
    if sub_surface is not None and cfg.geometry_weight > 0 and "refine_logits" in out:
        target, weight = sub_surface  # (2B, M', 3), (2B, M')
        partner, partner_weight = target.roll(B, dims=0)[:D], weight.roll(B, dims=0)[:D]
        target, weight = target[:D], weight[:D]  # (D, M', 3), (D, M')
        refine_geo = geometry_loss(out["refine_points_query"], out["refine_points_ref"], target, weight, dR_gt)
        if cfg.match_weight > 0:
            sub_targets = match_targets(target, weight, partner, partner_weight, dR_gt,
                                        cfg.match_radius)  # (D, M') the true reference sub-cell
            refine_match = match_loss(out["refine_logits"], window_targets(sub_targets, out["refine_window"]))
    loss = (cfg.rec_weight * rec + cfg.mask_weight * mask + cfg.rot_weight * rot + cfg.pts_weight * pts
            + cfg.geometry_weight * (geo + refine_geo) + cfg.match_weight * (match + refine_match)
            + cfg.matchability_weight * matchability)
    with torch.no_grad():
        err = angular_error_deg(out["dR"][:B], dR_gt[:B]).mean()
    return {"loss": loss, "rec": rec.detach(), "mask": mask.detach(), "rot": rot.detach(),
            "pts": pts.detach(), "geo": geo.detach(), "match": match.detach(), "matchability": matchability.detach(),
            "rot_error_deg": err, **({"refine_geo": refine_geo.detach(), "refine_match": refine_match.detach()}
                                     if sub_surface is not None else {})}
