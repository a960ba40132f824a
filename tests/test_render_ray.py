"""render.executor: ray on a local 2-CPU Ray cluster, against the process pool.

One run of tests/ray_cluster_run.py inside a loopback-only network namespace (Ray binds
to the machine's interfaces otherwise) is shared by every check: the executor starting
Ray itself, a worker SIGKILLed in the middle of an object, and ``--part 1/2``.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

import netns
from pipeline.params import load_params
from pipeline.rendering.run import render_index
from test_render_stage import build_index, index_rows, shard_digests, write_params

pytest.importorskip("ray")
pytestmark = [pytest.mark.slow, pytest.mark.skipif(netns.loopback_only_problem() is not None,
                                                   reason=str(netns.loopback_only_problem()))]
OBJECTS = 10  # 8 shapes, a file that is not a mesh, a speck that covers no pixel


@pytest.fixture(scope="module")
def ray_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("render_ray")
    index = build_index(base / "meshes")
    params = write_params(base / "params.yaml", image_size=96)  # a task long enough to be killed inside
    config = load_params(params).render
    pool_summary, pool_manifest = render_index(index_rows(index), config, base / "pool", workers=2, progress=False)
    spec = {"index": str(index), "params": str(params),
            **{name: str(base / name) for name in ("started", "killed", "part", "cuda")}}
    (base / "spec.json").write_text(json.dumps(spec))
    command = netns.wrap([sys.executable, str(Path(__file__).with_name("ray_cluster_run.py")),
                          str(base / "spec.json"), str(base / "report.json")])
    # a hang still fails; 900 s because the cluster run takes 138 s alone on 2 cores and went past
    # 300 s beside two training processes (2026-12-17), which a shared CI machine may be running
    done = subprocess.run(command, env=netns.environment(), capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-6000:]
    report = json.loads((base / "report.json").read_text())
    return {"base": base, "index": index, "config": config, "pool": base / "pool", "pool_manifest": pool_manifest,
            "report": report, "log": done.stderr}


def _manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def test_tasks_run_on_loopback_and_the_cluster_size_is_logged(ray_runs):
    report = ray_runs["report"]
    workers = {worker for run in ("started", "killed", "part") for _, _, worker in report[run]["writes"]}
    assert workers and all(worker.startswith("127.0.0.1:") for worker in workers), workers
    assert "ray cluster: 1 node(s), 2 CPUs, 0 GPUs; 2 object task(s) at a time (1 CPU, 0 GPU each)" in \
        report["messages"]
    assert report["started"]["workers"] == 2
    assert not report["ray_running_after_started"]  # the executor stopped the Ray it started


def test_ray_shards_are_byte_identical_to_the_pools(ray_runs):
    started = ray_runs["base"] / "started"
    assert shard_digests(started) == shard_digests(ray_runs["pool"]) and len(shard_digests(started)) == 8
    assert _manifest(started) == ray_runs["pool_manifest"]
    assert json.loads((started / "rejects.json").read_text()) == \
        json.loads((ray_runs["pool"] / "rejects.json").read_text())
    run = ray_runs["report"]["started"]
    assert (run["rendered"], run["rejected"], run["complete"]) == (8, 2, True)


def test_killed_worker_object_is_retried_and_written_exactly_once(ray_runs):
    report, killed = ray_runs["report"], ray_runs["base"] / "killed"
    kill = report["kill"]
    assert kill, "no Ray worker was ever seen running an object task"
    writes = report["killed"]["writes"]
    assert Counter(object_id for object_id, _, _ in writes) == Counter({o: 1 for o, _, _ in writes})
    assert len(writes) == OBJECTS
    retried = [worker for object_id, _, worker in writes if object_id == kill["object_id"]]
    assert retried and retried[0] != f"127.0.0.1:{kill['pid']}"  # another worker finished it
    assert (report["killed"]["rendered"], report["killed"]["rejected"]) == (8, 2)  # not a crash reject
    assert shard_digests(killed) == shard_digests(ray_runs["pool"])
    assert not list(killed.glob(".*tmp*")) and not list((killed / "rejects").glob(".*tmp*"))


def test_ray_part_then_the_pool_resumes_the_rest(ray_runs, tmp_path):
    part = ray_runs["report"]["part"]
    assert part["rendered"] + part["rejected"] == OBJECTS // 2 and not part["complete"]
    merged = tmp_path / "merged"
    shutil.copytree(ray_runs["base"] / "part", merged)
    summary, manifest = render_index(index_rows(ray_runs["index"]), ray_runs["config"], merged, progress=False)
    assert summary.skipped == OBJECTS // 2 and summary.rendered + summary.rejected == OBJECTS // 2
    assert shard_digests(merged) == shard_digests(ray_runs["pool"]) and manifest == ray_runs["pool_manifest"]


def test_ray_rerun_of_a_finished_folder_renders_nothing_without_a_cluster(ray_runs, tmp_path):
    shutil.copytree(ray_runs["base"] / "started", tmp_path / "again")
    config = dataclasses.replace(ray_runs["config"], executor="ray", ray_address="127.0.0.1:1")  # never contacted
    summary, manifest = render_index(index_rows(ray_runs["index"]), config, tmp_path / "again", progress=False)
    assert (summary.rendered, summary.skipped) == (0, OBJECTS) and manifest == ray_runs["pool_manifest"]


@pytest.mark.skipif(any(Path(p).exists() for p in ("/dev/nvidia0", "/dev/kfd")), reason="this machine has a GPU")
def test_a_renderer_that_cannot_start_in_a_ray_task_fails_the_run_clearly(ray_runs):
    error = ray_runs["report"].get("cuda_error", "")
    assert error.startswith("render worker could not start: RuntimeError: render.blender.device: 'cuda' "
                            "requested but Blender sees no CUDA device"), error
    assert not list((ray_runs["base"] / "cuda").glob("views-*.arrow"))
