"""Would wSVD weights that know which query cells are co-visible help? A post-hoc head on a frozen model.

    python scripts/covisibility_probe.py MODEL TRAIN_SPLIT TEST_SPLIT STEPS

The oracle "matchable_only" of scripts/correspondence_oracles.py (weights 1 on the query cells
whose surface point the reference sees, 0 elsewhere) is about 3 deg better than the model's own
confidence, which sits near 1 everywhere. This trains a small MLP on the frozen model's refined
query-cell features, its match peak and confidence (BCE towards "has a true match", STEPS steps
of 32 training pairs) and scores the wSVD of the model's points weighted by it, beside the
weights on the true object cells, the predicted mask and the true co-visibility.
"""
import sys, torch, time, torch.nn as nn
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.pairs.loader import make_loader
from sacpose.checkpoint import load_model
from sacpose.geometry import angular_error_deg, weighted_svd_rotation
from sacpose.losses import match_targets
from sacpose.metrics import summarise_errors
from sacpose.attention import Mlp
from sacpose.fine_grid import cell_mask
torch.set_num_threads(2); torch.manual_seed(0)
model, _ = load_model(sys.argv[1]); cfg = model.cfg; model.eval()
for p in model.parameters(): p.requires_grad_(False)
cap = {}
orig = model.pose_head.forward
def hooked(feats, uv, *a, **k):
    cap["feats"] = feats
    return orig(feats, uv, *a, **k)
model.pose_head.forward = hooked
def run(batch):
    out = model(batch["query"], batch["ref"], symmetric=False, reconstruct=False)
    gt = batch["dR"].to(out["dR"].dtype)
    t_q, w_q, t_r, w_r = (batch[k] for k in ("query_points", "query_points_weight", "ref_points", "ref_points_weight"))
    target = match_targets(t_q, w_q, t_r, w_r, gt, 0.15)
    peak = out["match_log_prob"].exp().max(-1).values[..., None]
    x = torch.cat([cap["feats"], peak, out["confidence"][..., None]], -1)
    return out, gt, target, x
head = Mlp(cfg.embed_dim + 2, cfg.embed_dim, 1)
opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=0.01)
steps = int(sys.argv[4]); step = 0; t0 = time.time()
train = make_loader(sys.argv[2], cfg.image_size, 32, canonical=cfg.canonical_inplane, points_grid=cfg.points_grid, augment=True, shuffle=True)
while step < steps:
    for batch in train:
        with torch.no_grad(): out, gt, target, x = run(batch)
        logit = head(x)[..., 0]
        loss = nn.functional.binary_cross_entropy_with_logits(logit, (target >= 0).float())
        opt.zero_grad(); loss.backward(); opt.step(); step += 1
        if step % 50 == 0: print(step, float(loss.detach()), f"{time.time()-t0:.0f}s", flush=True)
        if step >= steps: break
test = make_loader(sys.argv[3], cfg.image_size, 64, canonical=cfg.canonical_inplane, points_grid=cfg.points_grid)
errors = {}; acc = [0, 0]
with torch.no_grad():
    for batch in test:
        out, gt, target, x = run(batch)
        p = torch.sigmoid(head(x)[..., 0])
        acc[0] += int(((p > 0.5) == (target >= 0)).sum()); acc[1] += target.numel()
        x_q, x_r = out["points_query"], out["points_ref"]
        pm = cell_mask(out["mask_logits"][:len(p)], cfg.match_grid).flatten(1)  # (B, M) predicted object fraction
        on_object = (batch["query_points_weight"] > 0).to(p)
        rows = {"model": out["dR"], "object_cells_true": weighted_svd_rotation(x_q, x_r, on_object + 1e-6),
                "mask_pred": weighted_svd_rotation(x_q, x_r, pm + 1e-6), "covis_pred": weighted_svd_rotation(x_q, x_r, p + 1e-6),
                "covis_pred_sq": weighted_svd_rotation(x_q, x_r, p.square() + 1e-6),
                "covis_pred_gt05": weighted_svd_rotation(x_q, x_r, (p > 0.5).to(p) + 1e-3),
                "covis_true": weighted_svd_rotation(x_q, x_r, (target >= 0).to(p) + 1e-6)}
        for k, v in rows.items(): errors.setdefault(k, []).append(angular_error_deg(gt, v))
print("cell accuracy", acc[0] / acc[1])
for k, v in errors.items():
    s = summarise_errors(torch.cat(v).numpy())
    print(f"{k:16s} mAE {s['mae_deg']:6.2f} med {s['median_deg']:6.2f} acc15 {100*s['acc15']:5.1f} acc30 {100*s['acc30']:5.1f} ({s['pairs']})")
