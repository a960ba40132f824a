"""Rotation solvers on one trained model's matches (points=match), scored on the same pairs.

The network's outputs are computed once per batch (the pair as given); each solver turns the same
match probabilities, monocular points and confidences into dR: the model's own wSVD of the soft
matches; EM over soft assignments from the model's dR (sigma fixed or annealed); arg-max matches
with reweighting; depth (z) of both point sets scaled; matches sharpened; the answer's angle scaled
(a check of the predictions' shrinkage towards small angles, not a solver):

    python scripts/solver_probe.py MODEL data/shards/test [--out probes/solver.json]
    python scripts/solver_probe.py MODEL data/shards/test --views mirror_swap --solvers wsvd,gm_irls,hard,top3,sharp2

With ``--views`` other than ``given`` each solver replaces the pose head's dR inside
``SACPose.estimate``, so every one of the model's test-time answers is solved that way and they are
averaged as evaluate averages them (one pass of the model per solver).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.geometry import angular_error_deg, weighted_svd_rotation  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402


def match_prob(out):
    if "match_log_prob" in out:
        p = out["match_log_prob"].exp()
    else:
        p = torch.softmax(out["match_logits"], -1)
    return p / p.sum(-1, keepdim=True).clamp_min(1e-12)


def soft_procrustes(x_q, x_r, W):
    """x_q (B, K, 3), x_r (B, K', 3), W (B, K, K') -> R, t minimising sum W_ij ||x_r_j - R x_q_i - t||^2."""
    total = W.sum((1, 2), keepdim=True).clamp_min(1e-12)[..., 0]  # (B, 1)
    mu_q = (W.sum(2)[..., None] * x_q).sum(1) / total  # (B, 3)
    mu_r = (W.sum(1)[..., None] * x_r).sum(1) / total  # (B, 3)
    qc, rc = x_q - mu_q[:, None], x_r - mu_r[:, None]
    H = torch.einsum("bij,bia,bjc->bac", W, qc, rc)  # (B, 3, 3)
    U, S, Vh = torch.linalg.svd(H.double())
    V = Vh.mT
    d = torch.det(V @ U.mT)
    Dg = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = (V @ Dg @ U.mT).to(x_q.dtype)
    t = mu_r - (R @ mu_q[..., None])[..., 0]
    return R, t


def em_solver(out, sigmas, prior_power=1.0, use_conf=True):
    """EM over soft assignments starting from the network's own dR; sigma anneals through ``sigmas``."""
    x_q, x_r = out["points_query"], out["points_ref_own"]
    P = match_prob(out) ** prior_power
    c = out["confidence"] if use_conf else torch.ones_like(out["confidence"])
    R = out["dR"]
    share = (c / c.sum(-1, keepdim=True))[..., None]
    t = (share * out["points_ref"]).sum(1) - (R @ (share * x_q).sum(1)[..., None])[..., 0]
    for sigma in sigmas:
        pred = x_q @ R.mT + t[:, None]  # (B, K, 3)
        r2 = torch.cdist(pred, x_r).square()  # (B, K, K')
        W = c[..., None] * P * torch.exp(-r2 / (2 * sigma * sigma))
        R, t = soft_procrustes(x_q, x_r, W)
    return R


def hard_irls(out, sigmas):
    """Best match per query cell, then iteratively reweighted wSVD (Gaussian weights of the residuals)."""
    x_q, x_r_all = out["points_query"], out["points_ref_own"]
    P = match_prob(out)
    peak, idx = P.max(-1)
    x_r = torch.gather(x_r_all, 1, idx[..., None].expand(-1, -1, 3))
    w0 = out["confidence"] * peak
    R = weighted_svd_rotation(x_q, x_r, w0, centre=True)
    for sigma in sigmas:
        share = (w0 / w0.sum(-1, keepdim=True))[..., None]
        t = (share * x_r).sum(1) - (R @ (share * x_q).sum(1)[..., None])[..., 0]
        r2 = (x_q @ R.mT + t[:, None] - x_r).square().sum(-1)
        w = w0 * torch.exp(-r2 / (2 * sigma * sigma))
        R = weighted_svd_rotation(x_q, x_r, w, centre=True)
    return R


def gm_irls(out, iterations=3):
    """The soft matches reweighted by their residuals: Geman-McClure weights c s^2 / (s^2 + r^2), s^2 the
    median squared residual of the current dR (no scale to tune)."""
    x_q, x_r, c = out["points_query"], out["points_ref"], out["confidence"]
    w = c
    for _ in range(iterations):
        R = weighted_svd_rotation(x_q, x_r, w, centre=True)
        share = (w / w.sum(-1, keepdim=True).clamp_min(1e-12))[..., None]
        t = (share * x_r).sum(1) - (R @ (share * x_q).sum(1)[..., None])[..., 0]
        r2 = (x_q @ R.mT + t[:, None] - x_r).square().sum(-1)  # (B, K)
        s2 = r2.median(-1, keepdim=True).values.clamp_min(1e-8)
        w = c * s2 / (s2 + r2)
    return weighted_svd_rotation(x_q, x_r, w, centre=True)


def top_k_matches(out, k):
    """x^R the renormalised mean over each query cell's k most probable reference cells (k=1: arg-max)."""
    P = match_prob(out)
    values, index = P.topk(k, dim=-1)  # (B, K, k)
    values = values / values.sum(-1, keepdim=True)
    ref = out["points_ref_own"]  # (B, K', 3)
    picked = torch.gather(ref[:, None].expand(-1, index.shape[1], -1, -1), 2, index[..., None].expand(-1, -1, -1, 3))
    return weighted_svd_rotation(out["points_query"], (values[..., None] * picked).sum(2), out["confidence"], centre=True)


def z_scaled(out, k, power=1.0):
    """wSVD with both sides' monocular points' depth (z) scaled by k and matches sharpened by power."""
    scale = torch.tensor([1.0, 1.0, k])
    x_q, x_ref = out["points_query"] * scale, out["points_ref_own"] * scale
    P = match_prob(out) ** power
    P = P / P.sum(-1, keepdim=True)
    return weighted_svd_rotation(x_q, P @ x_ref, out["confidence"], centre=True)


def angle_scaled(R, k):
    from sacpose.geometry import matrix_to_axis_angle, axis_angle_to_matrix
    return axis_angle_to_matrix(matrix_to_axis_angle(R.double()) * k).to(R.dtype)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dir", type=Path)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--views", default="given", choices=("given", "swap", "mirror_swap"),
                        help="the model's test-time views, each answer solved by the solver (default: the pair as given)")
    parser.add_argument("--solvers", default=None, help="comma-separated subset (default all)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    model = load_model(args.model)[0].eval()
    loader = make_loader(args.split_dir, model.cfg.image_size, args.batch, canonical=model.cfg.canonical_inplane)
    solvers = {
        "wsvd": lambda o: o["dR"],
        "em_fixed20": lambda o: em_solver(o, [0.2] * 5),
        "em_fixed10": lambda o: em_solver(o, [0.1] * 5),
        "em_anneal": lambda o: em_solver(o, [0.4, 0.3, 0.2, 0.15, 0.1, 0.1]),
        "em_anneal_p05": lambda o: em_solver(o, [0.4, 0.3, 0.2, 0.15, 0.1, 0.1], prior_power=0.5),
        "hard_irls": lambda o: hard_irls(o, [0.3, 0.2, 0.1, 0.1]),
        "z1.5": lambda o: z_scaled(o, 1.5),
        "z2": lambda o: z_scaled(o, 2.0),
        "z3": lambda o: z_scaled(o, 3.0),
        "sharp2": lambda o: z_scaled(o, 1.0, 2.0),
        "sharp4": lambda o: z_scaled(o, 1.0, 4.0),
        "angle1.2": lambda o: angle_scaled(o["dR"], 1.2),
        "angle1.4": lambda o: angle_scaled(o["dR"], 1.4),
        "gm_irls": gm_irls,
        "hard": lambda o: top_k_matches(o, 1),
        "top3": lambda o: top_k_matches(o, 3),
    }
    if args.solvers:
        solvers = {name: solvers[name] for name in args.solvers.split(",")}
    errors = {k: [] for k in solvers}
    start = time.perf_counter()
    with torch.no_grad():
        if args.views == "given":  # the network once per batch, every solver on its outputs
            for batch in loader:
                out = model(batch["query"], batch["ref"], reconstruct=False)
                dR_gt = batch["dR"].to(out["dR"].dtype)
                for name, solve in solvers.items():
                    errors[name].append(angular_error_deg(dR_gt, solve(out)))
        else:  # each solver inside estimate: every test-time answer solved by it
            head_forward = model.pose_head.forward
            for name, solve in solvers.items():
                def forward(*inputs, _solve=solve, **options):
                    out = head_forward(*inputs, **options)
                    out["dR"] = _solve(out)
                    return out
                model.pose_head.forward = forward
                for batch in loader:
                    dR = model.estimate(batch["query"], batch["ref"], args.views)["dR"]
                    errors[name].append(angular_error_deg(batch["dR"].to(dR.dtype), dR))
            model.pose_head.forward = head_forward
    table = {}
    for name, errs in errors.items():
        s = summarise_errors(torch.cat(errs).double().numpy())
        table[name] = {k: s[k] for k in ("mae_deg", "median_deg", "acc15", "acc30")}
        print(f"{name:18s} mAE {s['mae_deg']:.2f}  median {s['median_deg']:.2f}  Acc@30 {s['acc30']:.3f}  "
              f"Acc@15 {s['acc15']:.3f}", flush=True)
    print(f"{time.perf_counter() - start:.1f} s")
    if args.out:
        args.out.write_text(json.dumps({"model": str(args.model), "split": str(args.split_dir), "views": args.views,
                                        "solvers": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
