"""``train.processes``: the train stage starts its own ``torchrun --standalone`` on this machine.

Two processes of B pairs see the same pairs, augmentations and initial weights each step as one
process of 2B (the sampler deals each step's pairs out by rank, the augmentation is keyed by the
pair) and DDP averages their gradients. L_geo and L_match are normalised by each process's own
count of matchable cells, so a pair's weight in the step differs a little: the same step's loss
to 1e-3 and nearly the same model, not the same bytes.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import yaml

from pipeline.params import load_params
from pipeline.train import build_model

from synthetic_views import build_packed
from tests.dvc_stages import stage_argv
from tests.tiny import tiny_params_sections

pytestmark = pytest.mark.slow
TRAIN = {"epochs": 1, "max_steps": 4, "warmup_steps": 0, "log_every_steps": 1, "workers": 0, "device": "cpu",
         "grad_clip": 0.0}


def train_stage(workdir, data, **train) -> tuple[dict, str]:
    """Run dvc.yaml's train command in ``workdir`` over ``data``: (the model file's weights, the log)."""
    (workdir / "data").symlink_to(data)
    (workdir / "params.yaml").write_text(yaml.safe_dump({**tiny_params_sections(), "train": {**TRAIN, **train}}))
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "OMP_NUM_THREADS")}
    done = subprocess.run(stage_argv("train") + ["--params", "params.yaml"], cwd=workdir, capture_output=True,
                          text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-6000:]
    return torch.load(workdir / "models" / "sacpose.pt", weights_only=False)["model"], done.stderr


def logged(workdir, name: str) -> list[float]:
    rows = (workdir / "dvclive" / "plots" / "metrics" / "train" / f"{name}.tsv").read_text().split("\n")[1:]
    return [float(r.split("\t")[1]) for r in rows if r]


def test_two_processes_train_nearly_the_model_one_process_trains_on_their_pairs(tmp_path):
    data = build_packed(tmp_path / "data", size=48, depth=True)["root"]
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    one, _ = train_stage(tmp_path / "one", data, batch_size=4, processes=1)
    two, log = train_stage(tmp_path / "two", data, batch_size=2, processes=2)
    assert "torch.distributed.run --standalone --nproc_per_node=2" in log
    assert "weights identical on all 2 ranks" in log
    # the first step: the same weights on the same pairs (a rank's own half scores 4 % off here)
    first_one, first_two = logged(tmp_path / "one", "loss")[0], logged(tmp_path / "two", "loss")[0]
    assert abs(first_two - first_one) < 1e-3 * abs(first_one), (first_one, first_two)
    assert logged(tmp_path / "one", "mask")[0] == pytest.approx(logged(tmp_path / "two", "mask")[0], rel=1e-5)
    assert one.keys() == two.keys()
    initial = build_model(load_params(tmp_path / "one" / "params.yaml")).state_dict()
    trained = sum(float(((one[k] - initial[k]) ** 2).sum()) for k in one) ** 0.5  # what four steps moved
    differ = sum(float(((one[k] - two[k]) ** 2).sum()) for k in one) ** 0.5
    assert trained > 1e-2
    assert differ < 0.1 * trained, f"two processes differ from one by {differ} (training moved {trained})"


def test_a_failed_process_fails_the_stage_with_the_resume_hint(tmp_path):
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "data").symlink_to(tmp_path / "no-shards")  # every rank fails to open data/shards/train
    params = {**tiny_params_sections(), "train": {**TRAIN, "batch_size": 2, "processes": 2}}
    (tmp_path / "bad" / "params.yaml").write_text(yaml.safe_dump(params))
    done = subprocess.run(stage_argv("train") + ["--params", "params.yaml"], cwd=tmp_path / "bad",
                          capture_output=True, text=True, timeout=300)
    assert done.returncode != 0
    assert "training in 2 processes failed" in done.stderr and "resumes from" in done.stderr, done.stderr[-3000:]
    assert not (tmp_path / "bad" / "models" / "sacpose.pt").exists()
