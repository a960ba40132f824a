"""Regression gate: fail a scheduled retrain whose unseen-category metrics got worse.

    python -m pipeline.stages.gate [--params params.yaml] [--metrics metrics/eval.json] [--baseline PATH]

Compares ``metrics/eval.json`` with the committed baseline (``gate.baseline``) for
``gate.split`` / ``gate.method`` and exits 1 when mAE rose by more than
``gate.max_mae_increase_deg`` or Acc@30 fell by more than ``gate.max_acc30_drop``.
"""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

from pipeline.cli import stage_parser, start_stage
from pipeline.params import GateConfig

log = logging.getLogger("pipeline.stages.gate")
SECTIONS = ("gate",)  # the params sections this stage reads (dvc.yaml: its params)


class GateError(ValueError):
    """A metrics file that cannot be compared (missing, or without the split/method)."""


def read_summary(path: Path, split: str, method: str) -> dict:
    if not path.is_file():
        raise GateError(f"{path}: metrics file not found")
    try:
        report = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise GateError(f"{path}: not valid JSON: {err}") from None
    try:
        summary = report[split][method]
    except (KeyError, TypeError):
        raise GateError(f"{path}: has no {split}.{method} entry") from None
    if summary.get("mae_deg") is None or summary.get("acc30") is None:
        raise GateError(f"{path}: {split}.{method} has no mae_deg/acc30 (no pairs?)")
    return summary


def check(current: dict, baseline: dict, config: GateConfig) -> list[str]:
    """The reasons the gate fails (empty when it passes)."""
    failures = []
    mae_rise = current["mae_deg"] - baseline["mae_deg"]
    if mae_rise > config.max_mae_increase_deg:
        failures.append(f"mAE rose {mae_rise:.2f} deg ({baseline['mae_deg']:.2f} -> {current['mae_deg']:.2f}), "
                        f"more than gate.max_mae_increase_deg={config.max_mae_increase_deg}")
    acc_drop = baseline["acc30"] - current["acc30"]
    if acc_drop > config.max_acc30_drop:
        failures.append(f"Acc@30 fell {acc_drop:.3f} ({baseline['acc30']:.3f} -> {current['acc30']:.3f}), "
                        f"more than gate.max_acc30_drop={config.max_acc30_drop}")
    return failures


def main(argv=None) -> int:
    parser = stage_parser(__doc__.splitlines()[0])
    parser.add_argument("--metrics", type=Path, default=Path("metrics/eval.json"))
    parser.add_argument("--baseline", type=Path, default=None, help="override gate.baseline")
    args, params = start_stage(parser, argv, SECTIONS)
    config = params.gate
    try:
        current = read_summary(args.metrics, config.split, config.method)
        baseline = read_summary(args.baseline or Path(config.baseline), config.split, config.method)
    except GateError as err:
        log.error("%s", err)
        return 2
    failures = check(current, baseline, config)
    for failure in failures:
        log.error("gate: %s", failure)
    if not failures:
        log.info("gate passed: %s %s mAE %.2f (baseline %.2f), Acc@30 %.3f (baseline %.3f)", config.split,
                 config.method, current["mae_deg"], baseline["mae_deg"], current["acc30"], baseline["acc30"])
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
