"""Heads from refined query-keypoint features to the relative rotation (paper sec. 3.4-3.5).

correspondence (paper, ``model.points=ray``):
  pseudo-depth d = 3 + tanh(MLP_depth(f)) in (2, 4);
  query-frame point x^Q = normalise([x, y, d]) with x = 2u - 1 (right), y = 2v - 1 (down): the
    OpenCV camera axes (x right, y down, z forward), so x^Q lives in query-camera coordinates
    and the ground truth reference-frame point is dR_gt @ x^Q with dR_gt = R_ref @ R_query^T;
  reference-frame point and confidence: [x^R, logit c] = MLP_ref([f, PE(x^Q)]), c = sigmoid;
  dR = wSVD(x^Q -> x^R, weights c) about the origin.
``model.points=match`` (the CPU default, :class:`MatchingHead`): x^R a soft match among the reference
  keypoints' own monocular points.
dense (ablation 'Dense Reg.'): every keypoint regresses a 6D rotation; dR = GS(mean of the 6D).
global (ablation 'Global Reg.'): one 6D rotation from the mean-pooled keypoint features.
Every head maps (refined query features (D, K, C), their uv (D, K, 2), and each image's own
keypoint features (2B, K, C) and uv (2B, K, 2), stacked [query; reference]) to a dict with at least
"dR" (D, 3, 3); D = B at inference, 2B in symmetric training (direction d's query is image d, its
reference image d's partner).
"""

from __future__ import annotations


import torch
import torch.nn as nn
import torch.nn.functional as F

from .attention import Mlp
from .config import ModelConfig
from .correspondence import positional_encoding
from .interaction import swap_pair
from .geometry import rotation_6d_to_matrix, triangulate_depths, weighted_svd_rotation

DEPTH_CENTER, DEPTH_HALF_RANGE = 3.0, 1.0  # pseudo-depth in (2, 4)
IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def lift_to_query_frame(uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """uv (B, K, 2) in [0, 1], depth (B, K) -> x^Q = normalise([2u - 1, 2v - 1, d]) (B, K, 3)."""
    xy = 2.0 * uv - 1.0  # (B, K, 2) x right, y down
    return F.normalize(torch.cat([xy, depth[..., None]], dim=-1), dim=-1)


def _start_at(mlp: Mlp, bias: tuple[float, ...]) -> Mlp:
    """Start an MLP's output near `bias`: output weights scaled by 0.01 (not 0, so gradients flow)."""
    with torch.no_grad():
        mlp.fc2.weight.mul_(0.01)
        mlp.fc2.bias.copy_(torch.tensor(bias))
    return mlp


class CorrespondenceHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.embed_dim
        self.pe_freqs, self.confidence = cfg.pe_freqs, cfg.confidence
        self.svd_floor = cfg.svd_gradient_floor  # rays share the camera centre: wSVD about the origin
        self.depth = Mlp(C, C, 1)  # MLP_depth
        self.ref = Mlp(C + 3 + 6 * cfg.pe_freqs, C, 4 if cfg.confidence else 3)  # MLP_ref

    def forward(self, feats: torch.Tensor, uv: torch.Tensor, *unused) -> dict[str, torch.Tensor]:
        depth = DEPTH_CENTER + DEPTH_HALF_RANGE * torch.tanh(self.depth(feats)[..., 0])  # (B, K)
        x_q = lift_to_query_frame(uv, depth)  # (B, K, 3) query frame
        out = self.ref(torch.cat([feats, positional_encoding(x_q, self.pe_freqs)], dim=-1))  # (B, K, 3|4)
        x_r = out[..., :3]  # (B, K, 3) reference frame
        conf = torch.sigmoid(out[..., 3]) if self.confidence else torch.ones_like(depth)  # (B, K)
        dR = weighted_svd_rotation(x_q, x_r, conf, eps=self.svd_floor)  # (B, 3, 3): x_r ~ dR @ x_q
        return {"dR": dR, "points_query": x_q, "points_ref": x_r, "confidence": conf, "depth": depth}


class DenseRegressionHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp = _start_at(Mlp(cfg.embed_dim, cfg.embed_dim, 6), IDENTITY_6D)

    def forward(self, feats: torch.Tensor, uv: torch.Tensor, *unused) -> dict[str, torch.Tensor]:
        d6 = self.mlp(feats)  # (B, K, 6) one rotation per keypoint
        return {"dR": rotation_6d_to_matrix(d6.mean(dim=1))}  # (B, 3, 3)


class GlobalRegressionHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.mlp = _start_at(Mlp(cfg.embed_dim, cfg.embed_dim, 6), IDENTITY_6D)

    def forward(self, feats: torch.Tensor, uv: torch.Tensor, *unused) -> dict[str, torch.Tensor]:
        return {"dR": rotation_6d_to_matrix(self.mlp(feats.mean(dim=1)))}  # (B, 3, 3)


class MatchingHead(nn.Module):
    """``model.points=match``: x^R as a soft match among the reference keypoints' own 3D points.

    Every keypoint gets a monocular surface point X = MLP_mono([f, PE(2uv - 1)]) about the
    object's centre in its own camera's axes (supervised by the rendered depth). A query keypoint
    matches the reference keypoints by scaled cosine similarity of projections of its refined
    feature f^ and their features, s_ij / tau; the match probability is the dual softmax
    P_ij = softmax_j(s_ij / tau) softmax_i(s_ij / tau) (LoFTR, sec. 3.3: a query keypoint that others
    out-score for its best reference keypoint keeps little mass); x^Q = its own X, x^R = sum_j P_ij X_ref_j
    with P's rows renormalised, c = sigmoid(MLP_conf([f^, max_j P_ij])), and dR = wSVD(x^Q -> x^R, c),
    then re-solved on triangulated depths (``model.triangulate_iters``). The match probabilities are
    supervised directly (L_match, from the rendered surface points), so what is learned is local
    matching plus monocular shape, both of which transfer across categories better than a rotation
    regressed from pooled features.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        C = cfg.embed_dim
        self.pe_freqs, self.confidence, self.tau = cfg.pe_freqs, cfg.confidence, cfg.match_tau
        self.svd_floor, self.svd_centre = cfg.svd_gradient_floor, cfg.svd_centre
        self.triangulate_iters, self.triangulate_prior = cfg.triangulate_iters, cfg.triangulate_prior
        self.triangulate_train = cfg.triangulate_train
        self.mono = Mlp(C + 2 + 4 * cfg.pe_freqs, C, 3)  # MLP_mono
        self.to_query, self.to_key = nn.Linear(C, C), nn.Linear(C, C)
        self.conf = Mlp(C + 1, C, 1)  # MLP_conf

    def monocular_points(self, feats: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """(B, K, C), (B, K, 2) -> (B, K, 3) each keypoint's surface point about the object's centre."""
        return self.mono(torch.cat([feats, positional_encoding(2.0 * uv - 1.0, self.pe_freqs)], dim=-1))

    def forward(self, feats: torch.Tensor, uv: torch.Tensor, image_feats: torch.Tensor,
                image_uv: torch.Tensor) -> dict[str, torch.Tensor]:
        """feats (D, K, C) the query keypoints as refined, image_feats (2B, K', C) / image_uv (2B, K', 2)
        each image's own keypoints (the reference's are matched against their own features)."""
        D = feats.shape[0]
        x_own = self.monocular_points(image_feats, image_uv)  # (2B, K, 3) once per image
        x_q, x_ref = x_own[:D], swap_pair(x_own)[:D]  # (D, K, 3), (D, K', 3)
        q = F.normalize(self.to_query(feats), dim=-1)  # (D, K, C)
        k = F.normalize(self.to_key(swap_pair(image_feats)[:D]), dim=-1)  # (D, K', C)
        logits = (q @ k.mT) / self.tau  # (D, K, K')
        log_match = torch.log_softmax(logits, dim=-1) + torch.log_softmax(logits, dim=-2)  # (D, K, K') dual softmax
        out = {"match_logits": logits, "match_log_prob": log_match}
        dual = log_match.exp()
        match = dual / dual.sum(dim=-1, keepdim=True).clamp_min(1e-12)  # rows renormalised for x^R
        peak = dual.max(dim=-1).values[..., None]  # (D, K, 1) how mutual the best match is
        x_r = match @ x_ref  # (D, K, 3)
        conf = (torch.sigmoid(self.conf(torch.cat([feats, peak], dim=-1))[..., 0]) if self.confidence
                else torch.ones_like(x_q[..., 0]))  # (D, K)
        dR = weighted_svd_rotation(x_q, x_r, conf, eps=self.svd_floor, centre=self.svd_centre)  # (D, 3, 3)
        if self.triangulate_iters and (self.triangulate_train or not self.training):
            dR = self.triangulated_rotation(x_q, x_r, conf, dR)  # (D, 3, 3)
        out.update({"dR": dR, "points_query": x_q, "points_ref": x_r, "confidence": conf, "depth": x_q[..., 2],
                    "points_ref_own": x_ref})
        return out

    def triangulated_rotation(self, x_q: torch.Tensor, x_r: torch.Tensor, conf: torch.Tensor,
                              dR: torch.Tensor) -> torch.Tensor:
        """The CPU default's two-view refinement (``model.triangulate_iters``): the depths (z) of both
        sides' points re-estimated from dR by triangulation, then dR solved again, so many times.
        x_q, x_r (D, K, 3), conf (D, K), dR (D, 3, 3) -> dR (D, 3, 3)."""
        for _ in range(self.triangulate_iters):
            src, dst = triangulate_depths(x_q, x_r, conf, dR, self.triangulate_prior)  # (D, K, 3) each
            dR = weighted_svd_rotation(src, dst, conf, eps=self.svd_floor, centre=self.svd_centre)
        return dR


def build_pose_head(cfg: ModelConfig) -> nn.Module:
    if cfg.regression == "correspondence" and cfg.points == "match":
        return MatchingHead(cfg)
    return {"correspondence": CorrespondenceHead, "dense": DenseRegressionHead,
            "global": GlobalRegressionHead}[cfg.regression](cfg)
