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

import pyarrow.parquet as pq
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
        yield results["interfaces"], {run["name"]: run for run in results["runs"]}, results
    finally:
        if not os.environ.get("SACPOSE_KEEP_SCENARIO"):  # set: the runs' folders stay for a post-mortem
            shutil.rmtree(root, ignore_errors=True)


def step(run: dict, name: str) -> dict:
    return next(s for s in run["report"]["steps"] if s["name"] == name)


def executed(run: dict) -> list[str]:
    return re.findall(r"Running stage '([\w-]+)'", step(run, "Reproduce")["log"])


def restored(run: dict) -> list[str]:
    return re.findall(r"Stage '([\w-]+)' is cached - skipping run", step(run, "Reproduce")["log"])


def test_runs_with_loopback_alone(runs):
    interfaces, _, _ = runs
    names = re.findall(r"^\d+: ([\w@.-]+):", interfaces, flags=re.M)
    assert names == ["lo"]


def test_first_run_computes_everything_and_pushes(runs):
    _, by_name, _ = runs
    first = by_name["first"]
    assert first["exit"] == 0, first["output"][-3000:]
    assert step(first, "uses actions/cache@v4")["log"].startswith("cache hit")  # the venv of the prepare phase
    assert executed(first) == STAGES
    assert "6 objects in 3 categories" in step(first, "Reproduce")["log"]  # .obj and .ply files, all loaded
    # the test pairs are the unseen category's, both of its objects (split.test_categories: [cone])
    metrics = Path(first["artifacts"]) / "metrics" / "metrics"
    breakdown = json.loads((metrics / "eval_breakdown.json").read_text())
    assert list(breakdown["test"]["sacpose"]["per_category"]) == ["cone"]
    rows = pq.read_table(metrics / "predictions.parquet").to_pylist()
    tested = {r["object_id"] for r in rows if r["split"] == "test"}
    assert len(tested) == 2 and all(r["category"] == "cone" for r in rows if r["split"] == "test"), tested
    assert step(first, "Push the outputs and the run cache")["outcome"] == "success"
    assert "gate passed" in step(first, "Regression gate")["log"]


def test_second_machine_restores_every_stage_from_the_run_cache(runs):
    _, by_name, _ = runs
    first, second = by_name["first"], by_name["second"]
    assert second["exit"] == 0, second["output"][-3000:]
    assert executed(second) == [] and restored(second) == STAGES
    work = ("Pull the data and the run cache", "Reproduce")
    restore_s = sum(step(second, name)["seconds"] for name in work)
    compute_s = sum(step(first, name)["seconds"] for name in work)
    # The tiny config's compute is mostly process start-ups (about 50 s for 8 stages); a restore is
    # DVC's own bookkeeping, about 1.5 s a stage whatever the stage computed (about 15 s): a third.
    # On the default config the same restore is seconds against the half hour of training.
    assert restore_s < 0.5 * compute_s, (restore_s, compute_s)
    print(f"pull + repro: first run {compute_s:.1f} s, second machine {restore_s:.1f} s; "
          f"jobs {first['report']['seconds']:.1f} s and {second['report']['seconds']:.1f} s")


def test_learning_rate_change_reruns_train_evaluate_report_only(runs):
    _, by_name, _ = runs
    run = by_name["lr"]
    assert run["exit"] == 0, run["output"][-3000:]
    assert executed(run) == ["train", "evaluate", "report"]
    assert restored(run) == ["meshes", "split", "render", "pack", "eval_sets"]


def test_a_mesh_added_to_the_tracked_set_reruns_meshes_and_what_follows(runs):
    _, by_name, _ = runs
    run = by_name["mesh"]
    assert run["exit"] == 0, run["output"][-3000:]
    assert executed(run) == [s for s in STAGES if s != "eval_sets"]  # the extra sets do not read the main one
    assert "7 objects in 3 categories" in step(run, "Reproduce")["log"]  # box2.glb joined


def test_a_baseline_out_of_reach_fails_the_job_with_the_gate_message(runs):
    _, by_name, _ = runs
    run = by_name["gate"]
    assert run["exit"] == 1 and run["report"]["result"] == "failure"
    gate = step(run, "Regression gate")
    assert gate["outcome"] == "failure"
    assert re.search(r"gate: mAE rose [\d.]+ deg \(0\.00 -> [\d.]+\), more than gate\.max_mae_increase_deg", gate["log"])
    assert "gate: Acc@30 fell" in gate["log"]
    assert executed(run) == []  # nothing changed but the baseline: every stage came from the run cache
    assert step(run, "uses actions/upload-artifact@v4")["outcome"] == "success"  # if: always()


def test_the_summary_holds_the_metrics_diff_table(runs):
    _, by_name, _ = runs
    summary = by_name["lr"]["summary"]
    assert "## dvc metrics diff (vs main)" in summary
    table = summary.split("## dvc metrics diff (vs main)")[1].split("## Scoreboard")[0]
    header = next(line for line in table.splitlines() if line.startswith("|"))
    assert re.match(r"\|\s*Path\s*\|\s*Metric\s*\|\s*origin/main\s*\|\s*workspace\s*\|\s*Change\s*\|", header), header
    assert re.search(r"\|\s*metrics/headline\.json\s*\|\s*test\.mae\s*\|", table)


@pytest.mark.parametrize("name", ["wrong-credentials", "unreachable"])
def test_an_unusable_remote_fails_in_one_line_without_retraining(runs, name):
    _, by_name, _ = runs
    run = by_name[name]
    assert run["exit"] == 1
    pull = step(run, "Pull the data and the run cache")
    assert pull["outcome"] == "failure"
    lines = pull["log"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("::error::DVC remote s3://") and "ERROR" in lines[0], lines
    assert step(run, "Reproduce")["outcome"] == "skipped"


# --- shipping: branch, GTO tags, pull request, dvc artifacts get ---------------------------------

def shipped(before: dict, after: dict) -> dict:
    """The refs a run added to the bare repository."""
    return {name: commit for name, commit in after.items() if before.get(name) != commit}


def git_show(bare: str, spec: str) -> str:
    return subprocess.run(["git", "-c", "safe.directory=*", "-C", bare, "show", spec], capture_output=True, text=True,
                          check=True).stdout


def model_sha256(run: dict) -> str:
    return re.search(r"model sha256 ([0-9a-f]{64})", step(run, "Ship the model")["log"]).group(1)


def test_a_passing_run_ships_a_branch_with_its_lock_and_the_version_tags(runs):
    _, by_name, results = runs
    first = by_name["first"]
    added = shipped({}, first["refs"])
    branch = next(name for name in added if name.startswith("refs/heads/retrain/"))
    assert re.fullmatch(r"refs/heads/retrain/\d{4}-\d{2}-\d{2}", branch)
    assert added["refs/tags/sacpose@v1.0.0"] == added["refs/tags/sacpose#prod#1"] == added[branch]
    lock = git_show(results["bare"], f"{branch.removeprefix('refs/heads/')}:dvc.lock")
    assert lock == (Path(first["artifacts"]) / "metrics" / "dvc.lock").read_text()  # the run's own dvc.lock
    assert "test" in json.loads(git_show(results["bare"], f"{added[branch]}:metrics/headline.json"))
    assert set(added) == {"refs/heads/main", branch, "refs/tags/sacpose@v1.0.0", "refs/tags/sacpose#prod#1"}


def test_the_pull_request_has_the_metrics_diff_and_the_scoreboard(runs):
    _, by_name, results = runs
    first_call = results["gh_calls"][0]
    args = first_call["args"]
    assert args[:2] == ["pr", "create"] and first_call["gh_token_set"]
    assert args[args.index("--base") + 1] == "main"
    assert args[args.index("--head") + 1].startswith("retrain/")
    body = first_call["body"]
    assert "## dvc metrics diff (vs main)" in body and "## Scoreboard" in body
    assert re.search(r"\|\s*metrics/headline\.json\s*\|\s*test\.mae\s*\|", body)
    assert "sacpose@v1.0.0" in body or "v1.0.0" in body
    assert len(results["gh_calls"]) == 3  # first, lr and mesh changed the model; second and gate did not ship


def test_nothing_is_shipped_when_nothing_changed_or_the_gate_fails(runs):
    _, by_name, _ = runs
    assert shipped(by_name["first"]["refs"], by_name["second"]["refs"]) == {}
    assert "nothing to ship" in step(by_name["second"], "Ship the model")["log"]
    assert shipped(by_name["mesh"]["refs"], by_name["gate"]["refs"]) == {"refs/heads/main": by_name["gate"]["refs"]["refs/heads/main"]}
    assert step(by_name["gate"], "Ship the model")["outcome"] == "skipped"
    later = shipped(by_name["second"]["refs"], by_name["lr"]["refs"])
    assert "refs/tags/sacpose@v1.1.0" in later and "refs/tags/sacpose#prod#2" in later
    assert any(re.fullmatch(r"refs/heads/retrain/\d{4}-\d{2}-\d{2}-2", name) for name in later)


def test_dvc_artifacts_get_returns_the_models_the_runs_trained(runs):
    _, by_name, results = runs
    prod, first = results["fetched"]["prod"], results["fetched"]["v1.0.0"]
    assert prod["exit"] == 0 and first["exit"] == 0, prod["output"][-2000:] + first["output"][-2000:]
    assert prod["sha256"] == model_sha256(by_name["mesh"])  # prod: the last version shipped
    assert first["sha256"] == model_sha256(by_name["first"])
    assert prod["sha256"] != first["sha256"]
    print(f"dvc artifacts get: prod {prod['sha256'][:16]} in {prod['seconds']} s, v1.0.0 {first['sha256'][:16]}")


def test_the_registry_says_which_version_is_in_prod_and_its_metrics(runs):
    _, _, results = runs
    registry = results["registry"]
    assert registry["exit"] == 0, registry["output"]
    lines = registry["output"].splitlines()
    assert lines[0].startswith("sacpose in prod: v1.2.0 (tag sacpose#prod#3")
    assert "gate passed" in lines[1]
    assert re.search(r"metrics: .*test\.mae [\d.]+", registry["output"])
    assert lines[-1] == "versions: v1.2.0 (prod), v1.1.0, v1.0.0"
