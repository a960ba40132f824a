"""`dvc repro` end to end on a tiny config, in a temporary copy of the repository.

One module-scoped run (meshes -> evaluate) is shared by the checks: every stage ran and
wrote its outputs, a second `dvc repro` does nothing, a forced rerun reproduces the same
output hashes, and a parameter or code change reruns exactly the stages it affects. A mesh set
from a folder of .obj/.ply/.glb files, with its own unseen category, is the retrain scenario's
(tests/test_retrain_workflow.py); `dvc exp run -S` is the imported-renders experiment's here.
"""
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
import yaml

from tests.dvc_stages import stage_argv
from tests.tiny import TINY_SIZES

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
STAGES = ["meshes", "split", "render", "pack", "train", "eval_sets", "evaluate", "report"]
TINY = {
    "meshes": {"objects_per_category": 2, "categories": ["car", "chair", "lamp", "mug"]},
    "render": {"image_size": 64, "views_per_object": 6, "workers": 1},
    "split": {"test_categories": ["lamp"], "val_fraction": 0.5},
    "pack": {"train_pairs_per_object": 4, "eval_pairs_per_object": 3, "min_mask_px": 10},
    "model": TINY_SIZES,  # params.yaml's model at the smallest size
    "train": {"epochs": 2, "batch_size": 4, "max_steps": 3, "warmup_steps": 0, "log_every_steps": 1},
    # one extra mesh set (evaluate.mesh_sets): the unseen category again, one flat colour per object
    "evaluate": {"mesh_sets": [{"name": "lamp_plain", "source": "procedural", "categories": ["lamp", "mug"],
                                "objects_per_category": 2, "appearance": {"parts": 0.0, "plain": 1.0}}]},
}


def _tiny_params(base: dict, overrides: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for section, values in overrides.items():
        out[section].update(values)
    return out


def _env(workdir: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "COV_"))}
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = str(workdir)  # the copy's code, not the checkout's
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    return env


def dvc(workdir: Path, *args: str, check: bool = True) -> str:
    result = subprocess.run([sys.executable, "-m", "dvc", *args], cwd=workdir, capture_output=True, text=True,
                            env=_env(workdir), timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(f"dvc {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")
    return result.stdout + result.stderr


def ran_stages(output: str) -> list[str]:
    return re.findall(r"Running stage '([\w-]+)'", output)


def copy_repository(dest: Path) -> None:
    tracked = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
    for name in tracked:
        src = ROOT / name
        if src.is_file() and not name.startswith(("dvc.lock",)):
            (dest / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / name)
    git = ["git", "-c", "user.email=ci@example.invalid", "-c", "user.name=ci"]
    subprocess.run(git + ["init", "-q"], cwd=dest, check=True)
    subprocess.run(git + ["add", "-A"], cwd=dest, check=True)
    subprocess.run(git + ["commit", "-qm", "copy"], cwd=dest, check=True)


def lock_hashes(workdir: Path, stages=STAGES) -> dict:
    lock = yaml.safe_load((workdir / "dvc.lock").read_text())["stages"]
    return {s: [(o["path"], o.get("md5")) for o in lock[s].get("outs", [])] for s in stages}


@pytest.fixture(scope="module")
def tiny_repo(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("repo")
    copy_repository(workdir)
    params = _tiny_params(yaml.safe_load((ROOT / "params.yaml").read_text()), TINY)
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    output = dvc(workdir, "repro")
    return workdir, output


def test_repro_runs_every_stage_and_writes_the_scoreboard(tiny_repo):
    workdir, output = tiny_repo
    assert ran_stages(output) == STAGES
    report = json.loads((workdir / "metrics" / "eval.json").read_text())
    breakdown = json.loads((workdir / "metrics" / "eval_breakdown.json").read_text())
    assert set(report) == {"test", "val", "lamp_plain"} == set(breakdown)
    headline = {"pairs", "mae_deg", "median_deg", "acc15", "acc30"}
    assert set(report["test"]["sacpose"]) == headline | {"auroc30"}  # the calibrated confidence's AUROC
    assert set(report["lamp_plain"]["sacpose"]) == headline | {"auroc30", "mae_sym_deg"}
    assert report["lamp_plain"]["sacpose"]["pairs"] == 4 * 3  # every object of the extra set a test object
    for method in ("sacpose", "identity", "canonical", "sift"):
        summary = report["test"][method]
        assert summary["pairs"] > 0
        assert headline <= set(summary) <= headline | {"auroc30"}  # headline numbers only
        assert list(breakdown["test"][method]["per_category"]) == ["lamp"]  # only the unseen category is tested
    assert (workdir / "models" / "sacpose.pt").is_file()
    # every figure follows from the per-pair predictions, recomputed here with plain numpy
    rows = pq.read_table(workdir / "metrics" / "predictions.parquet").to_pylist()
    for split, methods in report.items():
        for method, summary in methods.items():
            mine = [r for r in rows if r["split"] == split and r["method"] == method]
            dR_gt = np.array([r["dR_gt"] for r in mine]).reshape(-1, 3, 3)
            dR_pred = np.array([r["dR_pred"] for r in mine]).reshape(-1, 3, 3)
            cos = (np.einsum("pij,pij->p", dR_gt, dR_pred) - 1) / 2  # tr(A^T B) = sum of A * B
            errors = np.degrees(np.arccos(np.clip(cos, -1, 1)))
            assert np.allclose(errors, [r["error_deg"] for r in mine], atol=1e-6)
            assert summary["pairs"] == len(mine)
            assert np.isclose(summary["mae_deg"], errors.mean()) and np.isclose(summary["median_deg"], np.median(errors))
            assert np.isclose(summary["acc30"], np.mean(errors < 30))
            gt_angles = np.degrees(np.arccos(np.clip((np.trace(dR_gt, axis1=1, axis2=2) - 1) / 2, -1, 1)))
            if method == "identity":  # predicting no rotation errs by the ground-truth angle itself
                assert np.allclose(errors, gt_angles, atol=1e-6)

    shown = dvc(workdir, "metrics", "show")  # the headline: the model's numbers at a glance
    assert "test.mae" in shown and f"{round(report['test']['sacpose']['mae_deg'], 2):g}" in shown


def test_report_page_shows_existing_images_and_the_metrics(tiny_repo):
    from html.parser import HTMLParser
    workdir, _ = tiny_repo
    page = (workdir / "reports" / "index.html").read_text()

    class Collect(HTMLParser):
        def __init__(self):
            super().__init__()
            self.images, self.cells, self.in_cell = [], [], False

        def handle_starttag(self, tag, attrs):
            if tag == "img":
                self.images.append(dict(attrs)["src"])
            self.in_cell = tag == "td"

        def handle_endtag(self, tag):
            self.in_cell = False

        def handle_data(self, data):
            if self.in_cell:
                self.cells.append(data)

    parsed = Collect()
    parsed.feed(page)
    assert "qualitative_lamp.png" in parsed.images and "test_pairs.png" in parsed.images
    for name in parsed.images:
        assert (workdir / "reports" / name).is_file(), name
    report = json.loads((workdir / "metrics" / "eval.json").read_text())
    rows = [parsed.cells[i:i + 7] for i in range(0, len(parsed.cells), 7)]
    expected = [[split, method, str(s["pairs"]), f"{s['mae_deg']:.1f}", f"{s['median_deg']:.1f}",
                 f"{s['acc15']:.3f}", f"{s['acc30']:.3f}"] for split, methods in report.items()
                for method, s in methods.items()]
    assert rows == expected


def test_second_repro_does_nothing(tiny_repo):
    workdir, _ = tiny_repo
    output = dvc(workdir, "repro")
    assert ran_stages(output) == [] and "up to date" in output


def test_forced_rerun_reproduces_the_same_outputs(tiny_repo):
    """meshes through train, forced: what the stages after train make from the same model is
    checked where it matters (every figure of evaluate recomputed from its predictions, above)."""
    workdir, _ = tiny_repo
    before = lock_hashes(workdir)
    output = dvc(workdir, "repro", "--force", "train")  # train and every stage before it
    assert ran_stages(output) == STAGES[:STAGES.index("train") + 1]
    after = lock_hashes(workdir)
    for stage in ("meshes", "render", "split", "pack"):
        assert after[stage] == before[stage], stage
    # training on CPU is deterministic too (train.deterministic: true); dvclive's metrics
    # hold wall-clock throughput, so compare the model itself
    model = dict(after["train"])["models/sacpose.pt"]
    assert model == dict(before["train"])["models/sacpose.pt"]


def _mean_pair_angle(split_dir: Path) -> float:
    """The identity baseline's mAE from first principles: the mean ground-truth angle of the packed pairs."""
    from pipeline.pairs.loader import PairDataset
    from sacpose.geometry import angular_error_deg
    dataset = PairDataset(split_dir, 32, augment=False, canonical=False)
    dR = torch.stack([dataset[i]["dR"] for i in range(len(dataset))])
    return float(angular_error_deg(dR, torch.eye(3).expand_as(dR)).mean())


def test_experiment_on_imported_views_release_renders(tiny_repo, tmp_path):
    """The workspace's views in Zero123's layout, imported by an experiment: split to evaluate run unchanged."""
    from pipeline.formats.views_release import export_views_release

    workdir, _ = tiny_repo
    root, lvis = tmp_path / "views_release", tmp_path / "lvis-annotations.json"
    rendered = json.loads((workdir / "data" / "views" / "manifest.json").read_text())
    exported = export_views_release(workdir / "data" / "views", root, lvis)
    packed = json.loads((workdir / "data" / "shards" / "test" / "manifest.json").read_text())["counts"]
    output = dvc(workdir, "exp", "run", "-n", "zero123", "-S", f"meshes.source={root}",
                 "-S", f"meshes.lvis_annotations={lvis}", "-S", "render.backend=views_release",
                 "-S", "meshes.objects_per_category=1000")  # every exported object
    assert ran_stages(output) == STAGES
    views = json.loads((workdir / "data" / "views" / "manifest.json").read_text())
    assert (views["backend"], views["rejected"]) == ("views_release", 0)
    assert views["rendered"] == sum(len(ids) for ids in exported.values()) == rendered["rendered"]
    assert views["rows"] == rendered["rows"]
    shown = dvc(workdir, "exp", "show", "--json")
    assert str(root) in shown  # the experiment's params
    # the experiment's commit holds its headline (git-tracked, cache: false), so exp show has numbers
    experiment = _find(json.loads(shown), lambda d: d.get("name") == "zero123")
    scores = _find(experiment, lambda d: "metrics/headline.json" in d)["metrics/headline.json"]["data"]
    report = json.loads((workdir / "metrics" / "eval.json").read_text())
    assert scores["test"]["mae"] == round(report["test"]["sacpose"]["mae_deg"], 2)
    assert report["test"]["sacpose"]["pairs"] == packed["pairs"]  # the same pairs as from the rendered views
    assert report["test"]["identity"]["pairs"] == packed["pairs"]
    assert report["test"]["identity"]["mae_deg"] == pytest.approx(_mean_pair_angle(workdir / "data" / "shards" / "test"))


def _find(tree, match):
    """The first dict in a JSON tree (depth first) for which ``match`` is true."""
    if isinstance(tree, dict):
        if match(tree):
            return tree
        tree = list(tree.values())
    for child in tree if isinstance(tree, list) else ():
        found = _find(child, match)
        if found is not None:
            return found
    return None


def _train(workdir: Path, kill_after_epoch: int | None = None) -> subprocess.CompletedProcess | None:
    """Run the train stage; with ``kill_after_epoch``, SIGKILL it once that epoch's checkpoint exists."""
    import signal
    import time

    import torch
    command = stage_argv("train", workdir)  # the train stage as dvc.yaml runs it
    if kill_after_epoch is None:
        return subprocess.run(command, cwd=workdir, env=_env(workdir), capture_output=True, text=True, timeout=600)
    process = subprocess.Popen(command, cwd=workdir, env=_env(workdir), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    checkpoint = workdir / "models" / "checkpoints" / "last.pt"
    deadline = time.time() + 300
    while time.time() < deadline and process.poll() is None:
        if checkpoint.is_file() and torch.load(checkpoint, weights_only=False)["epoch"] >= kill_after_epoch:
            break
        time.sleep(0.05)
    assert process.poll() is None, "training finished before it could be interrupted"
    process.send_signal(signal.SIGKILL)
    process.wait()
    return None


def test_kill_9_mid_training_resumes_to_the_same_model(tiny_repo):
    import torch
    workdir, _ = tiny_repo
    params_text = (workdir / "params.yaml").read_text()
    _set(workdir, "train", "epochs", 10)
    _set(workdir, "train", "max_steps", 0)
    try:
        shutil.rmtree(workdir / "models" / "checkpoints", ignore_errors=True)
        assert _train(workdir).returncode == 0
        reference = torch.load(workdir / "models" / "sacpose.pt", weights_only=False)["model"]
        shutil.rmtree(workdir / "models" / "checkpoints")
        _train(workdir, kill_after_epoch=3)
        resumed = _train(workdir)
        assert resumed.returncode == 0 and "resuming from models/checkpoints/last.pt after epoch" in resumed.stderr
        final = torch.load(workdir / "models" / "sacpose.pt", weights_only=False)["model"]
        assert all(torch.equal(reference[k], final[k]) for k in reference)
    finally:
        (workdir / "params.yaml").write_text(params_text)
        dvc(workdir, "repro")  # back to the tracked state for the tests after this one


def _set(workdir: Path, section: str, key: str, value) -> None:
    params = yaml.safe_load((workdir / "params.yaml").read_text())
    params[section][key] = value
    (workdir / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def test_changes_rerun_exactly_the_affected_stages(tiny_repo):
    """Last in the module: it changes the workspace. A params change reruns the stages that read
    the key: `repro --dry` lists them without running them (dry, DVC cannot know whether their
    outputs change, so it stops there; the experiments above and the retrain scenario's learning-rate
    run rerun what follows for real). A code change whose outputs come out the same is run for real,
    to see DVC stop where they do."""
    workdir, _ = tiny_repo
    params_text = (workdir / "params.yaml").read_text()
    for section, key, value, readers in [("train", "lr", 0.01, ["train"]), ("split", "seed", 7, ["split"]),
                                         ("evaluate", "angle_bin_deg", 30.0, ["evaluate"]),
                                         ("render", "hfov_deg", 40.0, ["render", "eval_sets"]),
                                         ("pack", "seed", 3, ["pack", "eval_sets", "evaluate"])]:
        _set(workdir, section, key, value)
        assert sorted(ran_stages(dvc(workdir, "repro", "--dry"))) == sorted(readers), (section, key)
        (workdir / "params.yaml").write_text(params_text)
    assert ran_stages(dvc(workdir, "repro", "--dry")) == []
    with (workdir / "render" / "camera.py").open("a") as handle:
        handle.write("\n# a change to the render library\n")
    # render reruns, and meshes (views_release, which it can run, reads render.camera) and eval_sets;
    # their outputs come out byte-identical, so DVC stops there
    assert ran_stages(dvc(workdir, "repro")) == ["meshes", "render", "eval_sets"]
