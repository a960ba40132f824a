"""`dvc metrics show` at a glance: the headline and training numbers only, under 200 characters a line."""
import json
import subprocess
import sys
from pathlib import Path

import yaml

from pipeline.evaluation.scoring import at_a_glance
from pipeline.stages.train import training_summary

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_pipeline_e2e import copy_repository  # noqa: E402


def _method(mae: float, acc30: float = 0.5) -> dict:
    return {"pairs": 2160, "mae_deg": mae, "median_deg": mae - 5, "acc15": 0.2, "acc30": acc30, "auroc30": 0.7}


def _report(sections: list[str]) -> dict:
    """eval.json's shape: every section with the model and its baselines."""
    return {name: {"sacpose": _method(40.123456, 0.51234), "identity": _method(106.5), "canonical": _method(73.5)}
            for name in sections}


def test_the_headline_keeps_the_model_and_its_gain_over_canonical():
    glance = at_a_glance({**_report(["test", "val", "dev"]), "linemod": {"identity": _method(100.0)}})
    assert glance == {"test": {"mae": 40.12, "acc30": 0.5123, "gain": 33.38},
                      "val": {"mae": 40.12}, "dev": {"mae": 40.12, "gain": 33.38}}  # no model: no section


def test_training_keeps_the_last_loss_and_epoch_errors():
    live = {"train": {"loss": 43.78254, "lr": 1e-9, "pairs_per_s": 75.1}, "step": 608,
            "train_eval": {"mae_deg": 26.5695, "acc30": 0.68}, "val": {"mae_deg": 38.2115}}
    assert training_summary(live) == {"fit": {"loss": 43.783, "train_mae": 26.57, "val_mae": 38.212}}
    assert training_summary({"train": {"loss": 1.0}}) == {"fit": {"loss": 1.0}}  # before the first epoch's scores


def test_dvc_metrics_show_fits_a_terminal_line(tmp_path):
    copy_repository(tmp_path)
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    sections = ["test", "val"] + [spec["name"] for spec in params["evaluate"]["mesh_sets"]]
    (tmp_path / "metrics" / "headline.json").write_text(json.dumps(at_a_glance(_report(sections))))
    (tmp_path / "metrics" / "train.json").write_text(json.dumps(training_summary(
        {"train": {"loss": 43.78254}, "train_eval": {"mae_deg": 26.5695}, "val": {"mae_deg": 38.2115}})))
    shown = subprocess.run([sys.executable, "-m", "dvc", "metrics", "show"], cwd=tmp_path, capture_output=True,
                           text=True, check=True).stdout
    lines = shown.strip().splitlines()
    assert lines[0].split()[0] == "Path" and len(lines) == 3  # the two metrics files, nothing else
    assert {"test.mae", "test.gain", "fit.loss", f"{sections[-1]}.mae"} <= set(lines[0].split())
    assert max(len(line) for line in lines) < 200, shown
