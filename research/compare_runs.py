"""python -m research compare BASE OTHER [OTHER ...]: is one run's error really different from another's?

Each argument is a run's ``metrics`` folder (or its ``predictions.parquet``), as ``evaluate`` writes
it. For every set the runs share (test, val, each extra mesh set), the mean of the per-pair error
differences OTHER - BASE on the pairs both scored, with a 95 % interval from a bootstrap over
objects: the pairs of one object are not independent (a hard object is hard from every view), so
objects are what is resampled. An interval that straddles 0 says the two runs are not told apart
by that set; it does not include what another training seed would move (rerun with
``train.seed`` for that). ``--base-method canonical`` with the same run twice gives the model's gain over
a baseline on the same pairs, with its interval.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq


@dataclass(frozen=True)
class Difference:
    split: str
    pairs: int
    objects: int
    base_mae_deg: float
    other_mae_deg: float
    mean_difference_deg: float  # other - base, over the shared pairs
    low_deg: float  # 95 % bootstrap interval over objects
    high_deg: float


def read_errors(run: Path, method: str) -> dict[tuple[str, int], tuple[str, float]]:
    """(split, pair_id) -> (object_id, error_deg) of ``method`` in a run's predictions."""
    path = run / "predictions.parquet" if run.is_dir() else run
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no predictions.parquet (run `dvc repro evaluate` first)")
    table = pq.read_table(path, columns=["split", "method", "pair_id", "object_id", "error_deg"]).to_pydict()
    errors = {(s, int(p)): (o, float(e)) for s, m, p, o, e in zip(
        table["split"], table["method"], table["pair_id"], table["object_id"], table["error_deg"]) if m == method}
    if not errors:
        raise ValueError(f"{path}: no predictions of method {method!r}")
    return errors


def paired_difference(base: dict, other: dict, split: str, resamples: int = 2000, seed: int = 0) -> Difference | None:
    """OTHER - BASE on the pairs of ``split`` both runs scored; None if they share none."""
    keys = sorted(k for k in base if k[0] == split and k in other)
    if not keys:
        return None
    if any(base[k][0] != other[k][0] for k in keys):
        raise ValueError(f"{split}: the runs name different objects for the same pair ids (different packs?)")
    objects = np.array([base[k][0] for k in keys])
    base_err = np.array([base[k][1] for k in keys])
    diff = np.array([other[k][1] for k in keys]) - base_err  # (P,)
    _, owner = np.unique(objects, return_inverse=True)
    sums, counts = np.bincount(owner, diff), np.bincount(owner)  # per object, (O,)
    picks = np.random.default_rng(seed).integers(len(counts), size=(resamples, len(counts)))  # (R, O)
    boots = sums[picks].sum(1) / counts[picks].sum(1)  # (R,)
    low, high = np.percentile(boots, [2.5, 97.5])
    return Difference(split, len(keys), len(counts), float(base_err.mean()), float(base_err.mean() + diff.mean()),
                      float(diff.mean()), float(low), float(high))


def compare(base_run: Path, other_run: Path, method: str = "sacpose", resamples: int = 2000,
            seed: int = 0, base_method: str | None = None, skipped: list[str] | None = None) -> list[Difference]:
    """OTHER's ``method`` against BASE's ``base_method`` (default the same method) on every shared set.

    A set whose pairs name different objects in the two runs (another pack: e.g. a probe that changed the
    training families draws other validation objects) is an error, or, given a ``skipped`` list, left out
    and named there, so the sets the runs do share are still compared."""
    base, other = read_errors(base_run, base_method or method), read_errors(other_run, method)
    splits = sorted({k[0] for k in base} & {k[0] for k in other})
    results = []
    for split in splits:
        try:
            results.append(paired_difference(base, other, split, resamples, seed))
        except ValueError:
            if skipped is None:
                raise
            skipped.append(split)
    return [r for r in results if r is not None]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m research compare", description=__doc__.splitlines()[0])
    parser.add_argument("base", type=Path, help="the reference run's metrics folder or predictions.parquet")
    parser.add_argument("others", type=Path, nargs="+", help="runs compared against it")
    parser.add_argument("--method", default="sacpose", help="the method of the predictions compared")
    parser.add_argument("--base-method", default=None,
                        help="BASE's method, if another (e.g. `compare metrics metrics --base-method canonical`: the "
                             "model's gain over a baseline on the same pairs, with its interval)")
    parser.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap")
    parser.add_argument("--json", type=Path, help="also write the differences here")
    args = parser.parse_args(argv)
    report = {}
    for other in args.others:
        skipped: list[str] = []
        rows = compare(args.base, other, args.method, args.resamples, args.seed, args.base_method, skipped)
        report[str(other)] = [asdict(r) for r in rows]
        against = f"{args.base_method} of " if args.base_method else ""
        print(f"{other} ({args.method}) against {against}{args.base} (mAE deg):")
        for r in rows:
            print(f"  {r.split:<14} {r.base_mae_deg:6.2f} -> {r.other_mae_deg:6.2f}  {r.mean_difference_deg:+.2f} "
                  f"[{r.low_deg:+.2f}, {r.high_deg:+.2f}]  ({r.pairs} pairs, {r.objects} objects)")
        for split in skipped:
            print(f"  {split:<14} not compared: the runs' pairs name different objects (different packs)")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
