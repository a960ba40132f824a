"""Can a model pick the in-plane turn the canonical turn got wrong? Four hypotheses per pair.

    python scripts/inplane_hypotheses.py MODEL data/shards/test [--json out.json]

Every pair is scored as evaluate scores it (canonical frames), and again with the query turned
by a further 90, 180 and 270 deg (``torch.rot90`` of the model input, exact on the square grid;
the prediction is unfolded back). Printed: the mAE of each fixed turn, the best of the four
(an oracle: it reads the label), and the turn picked without the label by

  confidence   the highest mean confidence of the query cells
  cycle        the smallest angle between dR(query -> ref) and dR(ref -> query)^T (the model run
               both ways on the same turned images: a consistent answer agrees with itself)

and two that combine the four unfolded answers: ``mean`` (their chordal mean, projected to a
rotation by SVD) and ``medoid`` (the answer closest to the other three).

A model trained with ``train.augment_residual_turn_p`` has seen such turns; one trained only on
canonical turns has not, and its picks say so.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from pipeline.pairs.loader import make_loader
from sacpose.checkpoint import load_model
from sacpose.geometry import angular_error_deg, rot_z
from sacpose.metrics import summarise_errors

TURNS = (0, 1, 2, 3)  # quarter turns counter-clockwise on screen


def rz(quarter_turns: int) -> torch.Tensor:
    return rot_z(torch.tensor(np.pi / 2 * quarter_turns, dtype=torch.float32))  # (3, 3)


@torch.no_grad()
def score_split(model, loader) -> dict[str, np.ndarray]:
    errors, conf, cycle, mean_err, medoid_err = [], [], [], [], []  # (N, 4) x 3, (N,) x 2
    for batch in loader:
        dR_gt = batch["dR"].float()  # (B, 3, 3)
        per_turn_err, per_turn_conf, per_turn_cycle, per_turn_dR = [], [], [], []
        for k in TURNS:
            query = torch.rot90(batch["query"], k, dims=(-2, -1))  # turned counter-clockwise on screen
            fwd = model(query, batch["ref"], reconstruct=False)
            back = model(batch["ref"], query, reconstruct=False)
            dR = fwd["dR"] @ rz(-k)  # sacpose.preprocess.unfold_turns(dR', 90 k, 0): rot90 turns as the loader does
            per_turn_err.append(angular_error_deg(dR_gt, dR))
            per_turn_dR.append(dR)
            per_turn_conf.append(fwd["confidence"].mean(-1))
            per_turn_cycle.append(angular_error_deg(fwd["dR"], back["dR"].mT))
        errors.append(torch.stack(per_turn_err, -1))
        hyp = torch.stack(per_turn_dR, 1)  # (B, 4, 3, 3)
        mean_err.append(angular_error_deg(dR_gt, project_to_rotation(hyp.sum(1))))
        spread = angular_error_deg(hyp[:, :, None], hyp[:, None]).sum(-1)  # (B, 4) summed angle to the others
        medoid_err.append(torch.stack(per_turn_err, -1).gather(1, spread.argmin(-1, keepdim=True))[:, 0])
        conf.append(torch.stack(per_turn_conf, -1))
        cycle.append(torch.stack(per_turn_cycle, -1))
    return {name: torch.cat(v).double().numpy() for name, v in (("error", errors), ("confidence", conf), ("cycle", cycle),
                                                                 ("mean", mean_err), ("medoid", medoid_err))}


def project_to_rotation(M: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) -> the nearest rotation (chordal L2 mean of the summed hypotheses)."""
    U, _, Vt = torch.linalg.svd(M)
    d = torch.sign(torch.det(U @ Vt))
    return U @ torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1)) @ Vt


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("split", type=Path)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _ = load_model(args.model)
    loader = make_loader(args.split, model.cfg.image_size, 64, canonical=model.cfg.canonical_inplane)
    s = score_split(model, loader)
    rows = np.arange(len(s["error"]))
    picks = {f"turn {90 * k}": np.full(len(rows), k) for k in TURNS}
    picks["best of four (oracle)"] = s["error"].argmin(-1)
    picks["confidence"] = s["confidence"].argmax(-1)
    picks["cycle"] = s["cycle"].argmin(-1)
    report = {}
    for name, pick in picks.items():
        report[name] = summarise_errors(s["error"][rows, pick])
        report[name]["picked_0"] = float(np.mean(pick == 0))
        print(f"{name:24s} mAE {report[name]['mae_deg']:6.1f}  Acc@30 {report[name]['acc30']:.3f}  "
              f"Acc@15 {report[name]['acc15']:.3f}  kept turn 0 on {report[name]['picked_0']:.0%}")
    for name in ("mean", "medoid"):
        report[name] = summarise_errors(s[name])
        print(f"{name:24s} mAE {report[name]['mae_deg']:6.1f}  Acc@30 {report[name]['acc30']:.3f}  Acc@15 {report[name]['acc15']:.3f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
