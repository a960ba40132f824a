""".github/workflows/retrain.yml executed end to end against an S3 remote on loopback.

tests/retrain_scenario.py does the work (see its docstring): the workflow's steps run through
.ci/run_workflow.py as a non-root user in fresh clones, the S3 server is moto's server
mode, and everything after the venv is built runs in a network namespace with loopback alone.
Needs root (a user to create, a namespace to enter), like CI here.
"""
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "tests" / "retrain_scenario.py"
STAGES = ["meshes", "split", "render", "pack", "train", "eval_sets", "evaluate", "report"]  # dvc.yaml: render reads the split


def _can_isolate() -> str:
    if os.geteuid() != 0:
        return "needs root: creates the runner user and a network namespace"
    if not (shutil.which("unshare") and shutil.which("ip") and shutil.which("useradd")):
        return "needs unshare, ip and useradd"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, text=True)
    return "" if probe.returncode == 0 else f"cannot make a network namespace: {probe.stderr.strip()}"


@pytest.fixture(scope="module")
def runs():
    reason = _can_isolate()
    if reason:
        pytest.skip(reason)
    root = Path(tempfile.mkdtemp(prefix="sacpose-retrain-", dir="/tmp"))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        prepared = subprocess.run([sys.executable, str(SCENARIO), "prepare", str(root)], env=env,
                                  capture_output=True, text=True, timeout=1200)
        assert prepared.returncode == 0, prepared.stdout[-3000:] + prepared.stderr[-3000:]
        inner = f"ip link set lo up; exec {sys.executable} {SCENARIO} scenario {root}"
        ran = subprocess.run(["unshare", "-n", "sh", "-c", inner], env=env, capture_output=True, text=True,
                             timeout=2400)
        assert ran.returncode == 0, ran.stdout[-3000:] + ran.stderr[-3000:]
        results = json.loads((root / "results.json").read_text())
        yield results["interfaces"], {run["name"]: run for run in results["runs"]}
    finally:
        shutil.rmtree(root, ignore_errors=True)


def step(run: dict, name: str) -> dict:
    return next(s for s in run["report"]["steps"] if s["name"] == name)


def executed(run: dict) -> list[str]:
    return re.findall(r"Running stage '([\w-]+)'", step(run, "Reproduce")["log"])


def restored(run: dict) -> list[str]:
    return re.findall(r"Stage '([\w-]+)' is cached - skipping run", step(run, "Reproduce")["log"])


def test_runs_with_loopback_alone(runs):
    interfaces, _ = runs
    names = re.findall(r"^\d+: ([\w@.-]+):", interfaces, flags=re.M)
    assert names == ["lo"]


def test_first_run_computes_everything_and_pushes(runs):
    _, by_name = runs
    first = by_name["first"]
    assert first["exit"] == 0, first["output"][-3000:]
    assert step(first, "uses actions/cache@v4")["log"].startswith("cache hit")  # the venv of the prepare phase
    assert executed(first) == STAGES
    assert "6 objects in 3 categories" in step(first, "Reproduce")["log"]
    assert step(first, "Push the outputs and the run cache")["outcome"] == "success"
    assert "gate passed" in step(first, "Regression gate")["log"]


def test_second_machine_restores_every_stage_from_the_run_cache(runs):
    _, by_name = runs
    first, second = by_name["first"], by_name["second"]
    assert second["exit"] == 0, second["output"][-3000:]
    assert executed(second) == [] and restored(second) == STAGES
    work = ("Pull the data and the run cache", "Reproduce")
    restore_s = sum(step(second, name)["seconds"] for name in work)
    compute_s = sum(step(first, name)["seconds"] for name in work)
    assert restore_s < 0.2 * compute_s, (restore_s, compute_s)
    print(f"pull + repro: first run {compute_s:.1f} s, second machine {restore_s:.1f} s; "
          f"jobs {first['report']['seconds']:.1f} s and {second['report']['seconds']:.1f} s")


def test_learning_rate_change_reruns_train_evaluate_report_only(runs):
    _, by_name = runs
    run = by_name["lr"]
    assert run["exit"] == 0, run["output"][-3000:]
    assert executed(run) == ["train", "evaluate", "report"]
    assert restored(run) == ["meshes", "split", "render", "pack", "eval_sets"]


def test_a_mesh_added_to_the_tracked_set_reruns_meshes_and_what_follows(runs):
    _, by_name = runs
    run = by_name["mesh"]
    assert run["exit"] == 0, run["output"][-3000:]
    assert executed(run) == [s for s in STAGES if s != "eval_sets"]  # the extra sets do not read the main one
    assert "7 objects in 3 categories" in step(run, "Reproduce")["log"]


def test_a_baseline_out_of_reach_fails_the_job_with_the_gate_message(runs):
    _, by_name = runs
    run = by_name["gate"]
    assert run["exit"] == 1 and run["report"]["result"] == "failure"
    gate = step(run, "Regression gate")
    assert gate["outcome"] == "failure"
    assert re.search(r"gate: mAE rose [\d.]+ deg \(0\.00 -> [\d.]+\), more than gate\.max_mae_increase_deg", gate["log"])
    assert "gate: Acc@30 fell" in gate["log"]
    assert executed(run) == []  # nothing changed but the baseline: every stage came from the run cache
    assert step(run, "uses actions/upload-artifact@v4")["outcome"] == "success"  # if: always()


def test_the_summary_holds_the_metrics_diff_table(runs):
    _, by_name = runs
    summary = by_name["lr"]["summary"]
    assert "## dvc metrics diff (vs main)" in summary
    table = summary.split("## dvc metrics diff (vs main)")[1].split("## Scoreboard")[0]
    header = next(line for line in table.splitlines() if line.startswith("|"))
    assert re.match(r"\|\s*Path\s*\|\s*Metric\s*\|\s*origin/main\s*\|\s*workspace\s*\|\s*Change\s*\|", header), header
    assert re.search(r"\|\s*metrics/eval\.json\s*\|\s*test\.sacpose\.mae_deg\s*\|", table)


@pytest.mark.parametrize("name", ["wrong-credentials", "unreachable"])
def test_an_unusable_remote_fails_in_one_line_without_retraining(runs, name):
    _, by_name = runs
    run = by_name[name]
    assert run["exit"] == 1
    pull = step(run, "Pull the data and the run cache")
    assert pull["outcome"] == "failure"
    lines = pull["log"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("::error::DVC remote s3://") and "ERROR" in lines[0], lines
    assert step(run, "Reproduce")["outcome"] == "skipped"
