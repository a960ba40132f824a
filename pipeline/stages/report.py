"""Stage ``report``: pictures a person would rather look at, and one static page.

    python -m pipeline.stages.report [--params params.yaml] --metrics metrics/eval.json \
        --predictions metrics/predictions.parquet --plots metrics/plots --test-shards data/shards/test \
        --live-plots dvclive/plots/metrics --out reports

(dvc.yaml's command names every path.) Writes ``--out``: ``test_pairs.png`` (test pairs as the model sees them: query,
reference, masks), ``qualitative_<category>.png`` (the paper's figure: the query with the
pose drawn as axis arrows, ground truth in blue, prediction in green, R_query = dR^T R_ref,
for the best, median and worst pair of each unseen category), ``curves_test.png``
(accuracy vs threshold, error vs angle), ``learning_curve.png`` (train-subset and validation
mAE per epoch, from dvclive) and ``index.html`` (the metrics table, the per-object tables of
the real-image sections ``linemod`` / ``co3d`` when eval.json has them, and these images;
open it with any browser, no server).
"""
from __future__ import annotations

import html
import json
import logging
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from pipeline.cli import path_field, run_stage
from pipeline.pairs.loader import PairDataset, preview
from pipeline.params import Params
from sacpose.drawing import draw_axes
from sacpose.preprocess import fold_inplane

log = logging.getLogger("pipeline.stages.report")
SECTIONS = ("evaluate", "train")  # the params sections this stage reads (dvc.yaml: its params)
TILE = 192
GT_COLOUR, PRED_COLOUR = (40, 90, 255), (30, 200, 60)  # RGB: blue, green


def pose_tile(dataset: PairDataset, index: int, dR_pred: np.ndarray, caption: str) -> np.ndarray:
    """The query as the model sees it, with R_query (blue) and dR_pred^T R_ref (green)."""
    sample = dataset[index]
    p_query, p_ref = dataset.perturbations(index)
    R_query = fold_inplane(dataset.view_R[dataset.pairs["query"][index]], p_query.theta_deg)
    R_ref = fold_inplane(dataset.view_R[dataset.pairs["ref"][index]], p_ref.theta_deg)
    tiles = []
    for key in ("query", "ref"):
        tiles.append(np.ascontiguousarray(sample[key].permute(1, 2, 0).numpy()))  # uint8 from the loader
    draw_axes(tiles[0], R_query, GT_COLOUR, 3, labels=True)
    draw_axes(tiles[0], dR_pred.T @ R_ref, PRED_COLOUR, 2, labels=True)
    draw_axes(tiles[1], R_ref, GT_COLOUR, 2, labels=True)
    row = np.concatenate([tiles[0], np.full((TILE, 4, 3), 255, np.uint8), tiles[1]], axis=1)
    bar = np.full((20, row.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, caption, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, row], axis=0)


def qualitative(dataset: PairDataset, predictions, method: str, out: Path) -> dict[str, Path]:
    """Best, median and worst test pair of each category for ``method``; returns the PNG paths."""
    rows = [r for r in predictions if r["split"] == "test" and r["method"] == method]
    index_of = {int(pid): i for i, pid in enumerate(dataset.pairs["pair_id"])}
    written = {}
    for category in sorted({r["category"] for r in rows}):
        chosen = sorted((r for r in rows if r["category"] == category), key=lambda r: r["error_deg"])
        picks = [("best", chosen[0]), ("median", chosen[len(chosen) // 2]), ("worst", chosen[-1])]
        tiles = [pose_tile(dataset, index_of[int(r["pair_id"])], np.asarray(r["dR_pred"]).reshape(3, 3),
                           f"{label}: {r['object_id']} error {r['error_deg']:.1f} deg (gt {r['gt_angle_deg']:.0f})")
                 for label, r in picks]
        path = out / f"qualitative_{category}.png"
        cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(tiles, axis=0), cv2.COLOR_RGB2BGR))
        written[category] = path
    return written


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) of a dvclive metric TSV (header ``step<TAB>name``); empty arrays if absent."""
    if not path.is_file():
        return np.zeros(0), np.zeros(0)
    rows = [line.split("\t") for line in path.read_text().splitlines()[1:] if line.strip()]
    return np.array([float(r[0]) for r in rows]), np.array([float(r[1]) for r in rows])


def learning_curve(live_plots: Path, log_every_steps: int, out: Path) -> Path | None:
    """PNG of train-subset and validation mAE against the training step (dvclive's per-epoch logs)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = {name: read_curve(live_plots / split / "mae_deg.tsv")
              for name, split in (("training pairs (no augmentation)", "train_eval"),
                                  ("validation (seen categories, other objects)", "val"))}
    if not any(len(x) for x, _ in curves.values()):
        return None
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=120)
    for name, (x, y) in curves.items():
        if len(x):
            ax.plot(x * log_every_steps, y, marker="o", label=name)
    ax.set_xlabel("training step")
    ax.set_ylabel("mean angular error (deg)")
    ax.set_title("Learning curve")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def metrics_table(report: dict) -> str:
    """HTML table: split, method, pairs, mAE, median, Acc@15, Acc@30 (values from eval.json)."""
    head = "<tr><th>split</th><th>method</th><th>pairs</th><th>mAE (deg)</th><th>median (deg)</th>" \
           "<th>Acc@15</th><th>Acc@30</th></tr>"
    cells = []
    for split, methods in report.items():
        for method, s in methods.items():
            if method == "protocol":  # a real-image section's settings: in real_tables
                continue
            values = [s["pairs"], f"{s['mae_deg']:.1f}", f"{s['median_deg']:.1f}", f"{s['acc15']:.3f}",
                      f"{s['acc30']:.3f}"]
            cells.append(f"<tr><td>{html.escape(split)}</td><td>{html.escape(method)}</td>"
                         + "".join(f"<td>{v}</td>" for v in values) + "</tr>")
    return f"<table id=\"metrics\">{head}{''.join(cells)}</table>"


# The paper's rows beside the real-image sections: (mAE, Acc@30 %, Acc@15 %), docs/protocol.md's tables.
PUBLISHED = {
    "linemod": {"SAC-Pose": (27.2, 76.2, 41.8), "DVMNet": (36.8, 55.1, 23.8), "3DAHV": (41.7, 61.5, 29.9),
                "SuperGlue": (64.8, 26.2, 14.3)},
    "co3d": {"SAC-Pose": (14.2, 93.6, 80.2), "DVMNet": (19.9, 85.9, 62.3), "3DAHV": (28.5, 83.5, 71.0),
             "SuperGlue": (67.2, 45.2, 37.7)},
}


def real_tables(report: dict, breakdown: dict) -> str:
    """HTML per real-image section (linemod, co3d): its protocol, per-object (or per-category)
    mAE / Acc@30 of each method (from the breakdown), and the paper's published rows beside them."""
    parts = []
    for name in ("linemod", "co3d"):
        if not report.get(name):
            continue
        section = {method: {**breakdown.get(name, {}).get(method, {}), **summary}
                   for method, summary in report[name].items()}
        section["protocol"] = breakdown.get(name, {}).get("protocol", {})
        methods = [m for m in section if m != "protocol"]
        per = "per_object" if "per_object" in section[methods[0]] else "per_category"
        groups = list(section[methods[0]][per])
        head = "<tr><th>method</th>" + "".join(f"<th>{html.escape(g)}<br>mAE / Acc@30</th>" for g in groups) + \
               f"<th>{html.escape(section['protocol'].get('average', 'all'))}<br>mAE / Acc@30 / Acc@15</th></tr>"
        rows = []
        for method in methods:
            s = section[method]
            cells = [f"{s[per][g]['mae_deg']:.1f} / {100 * s[per][g]['acc30']:.1f}" for g in groups]
            cells.append(f"{s['mae_deg']:.1f} / {100 * s['acc30']:.1f} / {100 * s['acc15']:.1f}")
            rows.append(f"<tr><td>{html.escape(method)}</td>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
        for method, (mae, acc30, acc15) in PUBLISHED[name].items():
            rows.append(f"<tr><td>{html.escape(method)} (paper)</td>" + "<td></td>" * len(groups) +
                        f"<td>{mae:.1f} / {acc30:.1f} / {acc15:.1f}</td></tr>")
        protocol = ", ".join(f"{k}: {v}" for k, v in section["protocol"].items())
        parts.append(f"<h2>{html.escape(name)}: real photographs</h2><p>{html.escape(protocol)}</p>"
                     f"<table id=\"{name}\">{head}{''.join(rows)}</table>")
    return "".join(parts)


def write_page(report: dict, breakdown: dict, images: dict[str, Path], out: Path) -> Path:
    figures = "".join(f"<figure><img src=\"{html.escape(p.name)}\" alt=\"{html.escape(t)}\">"
                      f"<figcaption>{html.escape(t)}</figcaption></figure>" for t, p in images.items())
    page = f"""<!doctype html>
<html><head><meta charset="utf-8"><title>SAC-Pose report</title>
<style>body{{font-family:sans-serif;margin:2em}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px;text-align:right}}
figure{{display:inline-block;margin:1em;vertical-align:top}}img{{max-width:900px}}</style></head>
<body><h1>SAC-Pose: relative rotation on unseen categories</h1>
<p>test = unseen categories, val = seen categories. Pose arrows: ground truth blue, prediction green.</p>
{metrics_table(report)}
{real_tables(report, breakdown)}
{figures}
</body></html>
"""
    path = out / "index.html"
    path.write_text(page)
    return path


def reliability_plot(report: dict, breakdown: dict, out: Path, method: str = "sacpose") -> Path | None:
    """The model's confidence (P(error < 30 deg)) against what happened, per split and mesh set, with each AUROC."""
    sections = {name: part[method]["reliability30"] for name, part in breakdown.items()
                if isinstance(part.get(method), dict) and "reliability30" in part[method]}
    if not sections:
        return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axis = plt.subplots(figsize=(5, 4.5))
    axis.plot([0, 1], [0, 1], color="grey", lw=1, ls="--")
    for name, bins in sections.items():
        score = report.get(name, {}).get(method, {}).get("auroc30")
        axis.plot([b["predicted"] for b in bins], [b["observed"] for b in bins], marker="o",
                  label=f"{name} (AUROC {score:.2f})" if score is not None else name)
    axis.set(xlabel="confidence: predicted P(error < 30 deg)", ylabel="observed share of errors < 30 deg",
             xlim=(0, 1), ylim=(0, 1), title="reliability of the confidence")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100, metadata={"Software": None})
    plt.close(fig)
    return out


@dataclass(frozen=True)
class ReportPaths:
    """What the report stage reads and writes (dvc.yaml's command passes each)."""

    metrics: Path = path_field("evaluate's eval.json (headline numbers)")
    breakdown: Path = path_field("evaluate's eval_breakdown.json (per group, real-image protocols)")
    predictions: Path = path_field("evaluate's per-pair predictions")
    plots: Path = path_field("evaluate's plots folder (curves_test.png)")
    test_shards: Path = path_field("the packed test split")
    live_plots: Path = path_field("dvclive's plots/metrics folder")
    out: Path = path_field("the report folder to write")


def run(params: Params, paths: ReportPaths) -> Path:
    paths.out.mkdir(parents=True, exist_ok=True)
    report = json.loads(paths.metrics.read_text())
    breakdown = json.loads(paths.breakdown.read_text()) if paths.breakdown.is_file() else {}
    predictions = pq.read_table(paths.predictions).to_pylist()
    dataset = PairDataset(paths.test_shards, TILE, augment=False)
    rng = np.random.default_rng(params.evaluate.seed)
    chosen = np.sort(rng.choice(len(dataset), size=min(8, len(dataset)), replace=False))
    images = {"test pairs as the model sees them (query, reference, masks)": paths.out / "test_pairs.png"}
    cv2.imwrite(str(images[next(iter(images))]), cv2.cvtColor(preview(dataset, chosen), cv2.COLOR_RGB2BGR))
    curves = paths.plots / "curves_test.png"
    if curves.is_file():
        images["accuracy vs threshold and error vs angle, unseen categories"] = paths.out / "curves_test.png"
        shutil.copyfile(curves, paths.out / "curves_test.png")
    curve = learning_curve(paths.live_plots, params.train.log_every_steps, paths.out / "learning_curve.png")
    if curve is not None:
        images["learning curve: training pairs and validation, mAE per epoch"] = curve
    reliability = reliability_plot(report, breakdown, paths.out / "reliability.png")
    if reliability is not None:
        images["confidence against the observed rate of errors under 30 deg, per split and mesh set"] = reliability
    method = "sacpose" if "sacpose" in report.get("test", {}) else next(iter(report.get("test", {"identity": 0})))
    for category, path in qualitative(dataset, predictions, method, paths.out).items():
        images[f"{category}: best, median and worst pair ({method})"] = path
    page = write_page(report, breakdown, images, paths.out)
    log.info("wrote %s with %d images", page, len(images))
    return page


def main(argv=None) -> int:
    return run_stage(__doc__.splitlines()[0], ReportPaths, SECTIONS, run, log, argv)


if __name__ == "__main__":
    sys.exit(main())
