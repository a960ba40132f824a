"""Test-time solvers on one trained model: the rotation re-solved from the same matches, no training.

    python scripts/solver_probe.py MODEL data/shards/test [data/shards/val ...] [--out probes/solver.json]

The model's pose head gives per-cell points x^Q, soft-matched x^R, confidences c and (dual softmax)
the match probabilities over the reference cells. Each variant replaces only dR = wSVD(x^Q -> x^R, c):
``irls``, robust reweighting by the residuals (Geman-McClure, scale = the weighted median residual);
``hard``, x^R at each row's best match; ``top3``, the mean over each row's three best; ``sharp``, the
probabilities squared and renormalised (half the temperature at test time). Scored with the model's
test-time views (``model.test_time_views``) on the same pairs.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.loader import make_loader  # noqa: E402
from sacpose.checkpoint import load_model  # noqa: E402
from sacpose.geometry import weighted_svd_rotation  # noqa: E402
from sacpose.metrics import summarise_errors  # noqa: E402
from sacpose.training import rotation_errors  # noqa: E402


def _solve(out: dict, x_r: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    return weighted_svd_rotation(out["points_query"], x_r, conf, centre=True)


def _probabilities(out: dict) -> torch.Tensor:
    p = out["match_log_prob"].exp()  # (B, K, K')
    return p / p.sum(-1, keepdim=True).clamp_min(1e-12)


def default(out):
    return out["dR"]


def irls(out, iterations: int = 3):
    x_q, x_r, c = out["points_query"], out["points_ref"], out["confidence"]
    w = c
    for _ in range(iterations):
        R = _solve(out, x_r, w)
        share = (w / w.sum(-1, keepdim=True).clamp_min(1e-12))[..., None]
        t = (share * x_r).sum(-2, keepdim=True) - (share * (x_q @ R.mT)).sum(-2, keepdim=True)  # (B, 1, 3)
        r2 = (x_r - x_q @ R.mT - t).square().sum(-1)  # (B, K)
        scale2 = r2.median(dim=-1, keepdim=True).values.clamp_min(1e-8)
        w = c * scale2 / (scale2 + r2)
    return _solve(out, x_r, w)


def hard(out):
    p = _probabilities(out)
    best = p.argmax(-1)  # (B, K)
    x_r = torch.gather(out["points_ref_own"], 1, best[..., None].expand(-1, -1, 3))
    return _solve(out, x_r, out["confidence"])


def top3(out):
    p = _probabilities(out)
    values, index = p.topk(3, dim=-1)  # (B, K, 3)
    values = values / values.sum(-1, keepdim=True)
    ref = out["points_ref_own"]  # (B, K', 3)
    picked = torch.gather(ref[:, None].expand(-1, index.shape[1], -1, -1), 2, index[..., None].expand(-1, -1, -1, 3))
    return _solve(out, (values[..., None] * picked).sum(2), out["confidence"])


def sharp(out):
    p = _probabilities(out).square()
    p = p / p.sum(-1, keepdim=True).clamp_min(1e-12)
    return _solve(out, p @ out["points_ref_own"], out["confidence"])


VARIANTS = {"default": default, "irls": irls, "hard": hard, "top3": top3, "sharp": sharp}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("split_dirs", type=Path, nargs="+")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    model = load_model(args.model)[0]
    head_forward = model.pose_head.forward
    table = {}
    for split in args.split_dirs:
        loader = make_loader(split, model.cfg.image_size, 64, canonical=model.cfg.canonical_inplane)
        for name in args.variants.split(","):
            def forward(*a, _solver=VARIANTS[name], **k):
                out = head_forward(*a, **k)
                out["dR"] = _solver(out)
                return out
            model.pose_head.forward = forward
            start = time.perf_counter()
            s = summarise_errors(rotation_errors(model, loader, torch.device("cpu"))["error_deg"])
            table[f"{split}:{name}"] = {k: s[k] for k in ("mae_deg", "median_deg", "acc15", "acc30")}
            print(f"{str(split):28s} {name:8s} mAE {s['mae_deg']:.2f}  median {s['median_deg']:.2f}  "
                  f"Acc@15 {s['acc15']:.3f}  Acc@30 {s['acc30']:.3f}  {time.perf_counter() - start:.0f} s", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"model": str(args.model), "scores": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
