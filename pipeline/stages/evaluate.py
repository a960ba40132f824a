"""Stage ``evaluate``: the unseen-category scoreboard, model beside baselines on the same pairs.

    python -m pipeline.stages.evaluate [--params params.yaml] --shards data/shards --model models/sacpose.pt \
        --metrics metrics/eval.json --headline metrics/headline.json --breakdown metrics/eval_breakdown.json \
        --predictions metrics/predictions.parquet --plots metrics/plots --eval-sets data/eval_sets

(dvc.yaml's command names every path.) For ``test`` (unseen categories) and ``val`` (seen
categories), for the model and every baseline in ``evaluate.baselines``: the headline numbers
(pairs, mAE, median, Acc@15, Acc@30) in ``--metrics`` (``{split: {method: summary}}``; a further
benchmark adds a section beside test and val); the model's numbers at a glance in ``--headline``
(what ``dvc metrics show`` prints: per section mAE and the gain over ``canonical``); the
same per category and per ground-truth angle bin, and the pairs a baseline could not solve,
in ``--breakdown`` (same layout, not a DVC metric); per-pair predictions in ``--predictions``;
accuracy-vs-threshold and error-vs-angle plots under ``--plots`` (JSON for ``dvc plots``, PNG
for the README). With ``evaluate.linemod.root`` or ``evaluate.co3d.root`` set, also the
``linemod`` / ``co3d`` sections of real photographs (``pipeline.evaluation.real``), split the same way.
"""
from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.cli import path_field, run_stage
from pipeline.params import Params
from sacpose.checkpoint import load_model
from sacpose.training import resolve_device
from pipeline.evaluation.scoring import MODEL_NAME, at_a_glance, evaluate_split, headline, per_look, symmetry_breakdown

log = logging.getLogger("pipeline.stages.evaluate")
SECTIONS = ("evaluate", "meshes", "pack", "train")  # the params sections this stage reads (dvc.yaml: its params)


@dataclass(frozen=True)
class EvaluatePaths:
    """What the evaluate stage reads and writes (dvc.yaml's command passes each)."""

    shards: Path = path_field("packed splits: test/ and val/")
    model: Path = path_field("the trained model file")
    metrics: Path = path_field("eval.json to write: every method's numbers per section")
    headline: Path = path_field("headline.json to write: the model's numbers at a glance (the DVC metrics)")
    breakdown: Path = path_field("per-category and per-angle-bin numbers to write (not a DVC metric)")
    predictions: Path = path_field("per-pair predictions (parquet) to write")
    plots: Path = path_field("folder for the dvc plots JSON and PNGs")
    eval_sets: Path = path_field("packed extra mesh sets (stage eval_sets): <name>/test/")


def write_plots(split: str, curves: dict, out_dir: Path, bin_deg: float) -> None:
    """JSON tables for ``dvc plots`` (one column per method) and a PNG of both plots."""
    out_dir.mkdir(parents=True, exist_ok=True)
    methods = list(curves)
    accuracy = [{"threshold_deg": point["threshold_deg"], **{m: curves[m][0][i]["accuracy"] for m in methods}}
                for i, point in enumerate(curves[methods[0]][0])]
    bins = list(curves[methods[0]][1])
    by_angle = [{"gt_angle_deg": float(b.split("-")[0]) + bin_deg / 2,  # the bin's centre
                 **{m: curves[m][1][b]["mae_deg"] for m in methods}} for b in bins]
    (out_dir / f"accuracy_{split}.json").write_text(json.dumps(accuracy, indent=1))
    (out_dir / f"error_vs_angle_{split}.json").write_text(json.dumps(by_angle, indent=1))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for m in methods:
        left.plot([p["threshold_deg"] for p in accuracy], [p[m] for p in accuracy], label=m)
        right.plot([p["gt_angle_deg"] for p in by_angle], [p[m] for p in by_angle], marker="o", label=m)
    left.set(xlabel="threshold (deg)", ylabel="accuracy", title=f"{split}: accuracy vs threshold", xlim=(0, 180))
    right.set(xlabel="ground-truth relative angle (deg)", ylabel="mean error (deg)", title=f"{split}: error vs angle")
    for axis in (left, right):
        axis.grid(alpha=0.3)
        axis.legend()
    fig.tight_layout()
    fig.savefig(out_dir / f"curves_{split}.png", dpi=100, metadata={"Software": None})
    plt.close(fig)


PREDICTIONS_SCHEMA = pa.schema([
    ("split", pa.string()), ("method", pa.string()), ("pair_id", pa.int64()), ("object_id", pa.string()),
    ("category", pa.string()), ("dR_gt", pa.list_(pa.float64(), 9)), ("dR_pred", pa.list_(pa.float64(), 9)),
    ("gt_angle_deg", pa.float64()), ("error_deg", pa.float64()), ("confidence", pa.float64()),
])


def run(params: Params, paths: EvaluatePaths) -> dict:
    device = resolve_device(params.train.device)
    models = {}
    named = [(MODEL_NAME, paths.model)] + [(Path(p).stem, Path(p)) for p in params.evaluate.compare_models]
    for name, path in named:
        if path.is_file():
            models[name], checkpoint = load_model(path, device)
            log.info("model %s: %s (split %s)", name, path, str(checkpoint.get("split_digest", "?"))[:12])
        else:
            log.warning("%s not found: %s is not scored", path, name)
    report, breakdown, rows = {}, {}, []
    for split in ("test", "val"):
        if not (paths.shards / split / "manifest.json").is_file():
            log.warning("no %s split packed; skipped", split)
            continue
        baselines = params.evaluate.baselines if split == "test" else params.evaluate.val_baselines
        report[split], breakdown[split], curves, split_rows = evaluate_split(paths.shards / split, models, params,
                                                                             device, baselines)
        rows += split_rows
        if params.meshes.source == "procedural" and params.meshes.lvis_annotations is None:
            for method, by_look in per_look(split_rows, params.meshes, params.evaluate.thresholds_deg).items():
                breakdown[split][method]["per_look"] = by_look
        write_plots(split, curves, paths.plots, params.evaluate.angle_bin_deg)
        for method, summary in report[split].items():
            log.info("%s %-8s pairs %d  mAE %.1f  med %.1f  Acc@15 %.3f  Acc@30 %.3f", split, method,
                     summary["pairs"], summary["mae_deg"] or float("nan"), summary["median_deg"] or float("nan"),
                     summary["acc15"] or 0.0, summary["acc30"] or 0.0)
    for spec in params.evaluate.mesh_sets:  # the extra mesh sets: every pair a test pair of that set
        split_dir = paths.eval_sets / spec.name / "test"
        if not (split_dir / "manifest.json").is_file():
            raise SystemExit(f"{split_dir}: evaluate.mesh_sets {spec.name} is not packed (run the eval_sets stage)")
        report[spec.name], breakdown[spec.name], curves, set_rows = evaluate_split(
            split_dir, models, params, device, params.evaluate.val_baselines)
        rows += [{**row, "split": spec.name} for row in set_rows]
        if (split_dir.parent / "symmetries.json").is_file():  # the error up to symmetries beside the plain one
            breakdown[spec.name]["up_to_symmetry"] = symmetric = symmetry_breakdown(split_dir, set_rows, params)
            for method in report[spec.name]:
                report[spec.name][method]["mae_sym_deg"] = symmetric[method]["mae_deg"]
        write_plots(spec.name, curves, paths.plots, params.evaluate.angle_bin_deg)
        for method, summary in report[spec.name].items():
            log.info("%s %-8s pairs %d  mAE %.1f  Acc@30 %.3f", spec.name, method, summary["pairs"],
                     summary["mae_deg"] or float("nan"), summary["acc30"] or 0.0)
    from pipeline.evaluation.real import real_sections  # it scores with this module's functions: imported here, no cycle
    for section, (methods, section_rows) in real_sections(models, params, device).items():  # {} unless a root is set
        report[section] = {method: headline(summary) for method, summary in methods.items() if method != "protocol"}
        breakdown[section] = {method: {k: v for k, v in summary.items() if k not in report[section].get(method, {})}
                              for method, summary in methods.items()}
        rows += section_rows
    for path in (paths.metrics, paths.headline, paths.breakdown, paths.predictions):
        path.parent.mkdir(parents=True, exist_ok=True)
    paths.metrics.write_text(json.dumps(report, indent=1, sort_keys=False))
    paths.headline.write_text(json.dumps(at_a_glance(report), indent=1))
    paths.breakdown.write_text(json.dumps(breakdown, indent=1, sort_keys=False))
    pq.write_table(pa.Table.from_pylist(rows, schema=PREDICTIONS_SCHEMA), paths.predictions)
    return report


def main(argv=None) -> int:
    return run_stage(__doc__.splitlines()[0], EvaluatePaths, SECTIONS, run, log, argv)


if __name__ == "__main__":
    sys.exit(main())
