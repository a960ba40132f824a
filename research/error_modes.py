"""python -m research errors RUN [RUN ...]: what kind of wrong a run's answers are, per set.

Each argument is a run's ``metrics`` folder (or its ``predictions.parquet``). For every set, the share
of pairs in error bands (under 30 deg, 30 to 120, over 120) and how much of the mean error the wrong
answers carry, and for the large errors the axis of the error rotation ``E = dR_gt^T dR_pred`` in the
query camera's frame: ``view_axis`` is the mean of |axis . z| (the optical axis), 0.5 for axes drawn
uniformly on the sphere, 1 for pure in-plane turns. A set whose errors over 120 deg sit near the view
axis has an in-plane orientation problem (the answer is the right view, turned about the line of sight
by about half a turn), not a viewpoint one.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

COMMAND = "errors"  # python -m research COMMAND
BANDS_DEG = (30.0, 120.0)


def error_axes(dR_gt: np.ndarray, dR_pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle (deg) and unit axis of ``dR_gt^T dR_pred`` for (N, 3, 3) batches: ((N,), (N, 3)).

    Near 180 deg the skew part vanishes; the axis then comes from the symmetric part (E + I) / 2 =
    a a^T, its largest column normalised. The sign of an axis is arbitrary; callers use |a|.
    """
    E = np.swapaxes(dR_gt, -1, -2) @ dR_pred  # (N, 3, 3)
    cos = np.clip((np.trace(E, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.degrees(np.arccos(cos))  # (N,)
    skew = np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=-1)  # (N, 3)
    sym = (E + np.eye(3)) / 2.0  # (N, 3, 3)
    column = sym[np.arange(len(E)), :, np.argmax(np.diagonal(sym, axis1=-2, axis2=-1), axis=-1)]  # (N, 3)
    near_half_turn = (angle > 150.0)[:, None]
    axis = np.where(near_half_turn, column, skew)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-12)
    return angle, axis


def error_modes(run: Path, method: str = "sacpose") -> dict[str, dict]:
    """Per set: pairs, mAE, the share and the mAE contribution of each band, and the large errors' view axis."""
    path = run / "predictions.parquet" if run.is_dir() else run
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no predictions.parquet (run `dvc repro evaluate` first)")
    table = pq.read_table(path, columns=["split", "method", "dR_gt", "dR_pred"]).to_pydict()
    out = {}
    for split in sorted(set(table["split"])):
        rows = [i for i, (s, m) in enumerate(zip(table["split"], table["method"])) if s == split and m == method]
        if not rows:
            continue
        gt = np.array([table["dR_gt"][i] for i in rows], dtype=np.float64).reshape(-1, 3, 3)
        pred = np.array([table["dR_pred"][i] for i in rows], dtype=np.float64).reshape(-1, 3, 3)
        angle, axis = error_axes(gt, pred)
        low, high = BANDS_DEG
        bands = {"under_30": angle < low, "30_to_120": (angle >= low) & (angle <= high), "over_120": angle > high}
        summary = {"pairs": len(rows), "mae_deg": float(angle.mean())}
        for name, chosen in bands.items():
            summary[f"share_{name}"] = float(chosen.mean())
            summary[f"mae_from_{name}_deg"] = float(angle[chosen].sum() / len(angle))  # its part of the mean
        large = bands["over_120"]
        summary["over_120_view_axis"] = float(np.abs(axis[large, 2]).mean()) if large.any() else None
        out[split] = summary
    if not out:
        raise ValueError(f"{path}: no predictions of method {method!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m research {COMMAND}", description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="metrics folders or predictions.parquet files")
    parser.add_argument("--method", default="sacpose")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    result = {}
    for run in args.runs:
        try:
            result[str(run)] = modes = error_modes(run, args.method)
        except (FileNotFoundError, ValueError) as err:
            print(f"research errors: {err}", file=sys.stderr)
            return 2
        print(f"{run} ({args.method}): share of pairs [its part of the mAE], deg")
        for split, m in modes.items():
            axis = "-" if m["over_120_view_axis"] is None else f"{m['over_120_view_axis']:.2f}"
            print(f"  {split:14s} mAE {m['mae_deg']:6.2f}  <30 {m['share_under_30']:5.1%} [{m['mae_from_under_30_deg']:5.1f}]"
                  f"  30-120 {m['share_30_to_120']:5.1%} [{m['mae_from_30_to_120_deg']:5.1f}]"
                  f"  >120 {m['share_over_120']:5.1%} [{m['mae_from_over_120_deg']:5.1f}]  view axis of >120: {axis}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
