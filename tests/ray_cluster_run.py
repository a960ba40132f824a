"""The Ray half of tests/test_render_ray.py, run inside a network namespace of its own.

    unshare -n sh -c 'ip link set lo up; exec python tests/ray_cluster_run.py SPEC.json REPORT.json'

Loopback is the only interface there, so Ray can bind to nothing else. SPEC names the mesh
index, the params file and the output folders; REPORT receives what the test checks:

1. ``started``: the executor starts a local Ray itself (``ray_address: null``, 2 CPUs),
   renders the set and shuts Ray down;
2. on one cluster this script starts (2 CPUs), shared by the rest:
   ``killed``: the set again while a thread SIGKILLs the first Ray worker seen running
   an object task (its process title is ``ray::render:<object_id>``);
   ``part``: ``--part 1/2`` of the set;
   ``cuda_error``: Cycles asked for CUDA on a machine without a GPU (the run must fail).

Every shard or reject the driver writes is recorded (object, status, worker "ip:pid"):
the driver is the only writer, so that list is every write of the run.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pyarrow.parquet as pq  # noqa: E402

from pipeline.rendering import executors  # noqa: E402
from pipeline.params import load_params  # noqa: E402
from pipeline.rendering.tasks import RenderError  # noqa: E402
from pipeline.rendering.run import render_index
from render import BlenderConfig  # noqa: E402

WRITES: list[tuple[str, str, str]] = []
_write_result = executors.write_result


def recording_write_result(out_dir, task, result, data):
    WRITES.append((task.object_id, result.status, result.worker))
    _write_result(out_dir, task, result, data)


executors.write_result = recording_write_result


class Messages(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def object_task_processes() -> dict[int, str]:
    """pid -> object id of every process titled ``ray::render:<object_id>``."""
    found = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                title = open(f"/proc/{entry}/cmdline", "rb").read().split(b"\0")[0].decode(errors="replace")
            except OSError:
                continue
            if title.startswith("ray::render:"):
                found[int(entry)] = title[len("ray::render:"):].strip()
    return found


def kill_first_object_task(record: dict, stop: threading.Event) -> None:
    while not stop.is_set():
        for pid, object_id in object_task_processes().items():
            os.kill(pid, signal.SIGKILL)
            record.update(pid=pid, object_id=object_id, at=time.time())
            return
        time.sleep(0.002)


def run(name: str, rows, config, out: Path, report: dict, **kwargs) -> None:
    start = len(WRITES)
    summary, manifest = render_index(rows, config, out, progress=False, **kwargs)
    report[name] = {"writes": WRITES[start:], "rendered": summary.rendered, "rejected": summary.rejected,
                    "skipped": summary.skipped, "workers": summary.workers, "rejects": summary.rejects,
                    "complete": manifest["complete"]}


def main(spec_path: str, report_path: str) -> int:
    import dataclasses

    import ray

    spec = json.loads(Path(spec_path).read_text())
    messages = Messages()
    logging.getLogger("pipeline").addHandler(messages)
    logging.getLogger("pipeline").setLevel(logging.INFO)
    rows = pq.read_table(spec["index"]).to_pylist()
    config = dataclasses.replace(load_params(Path(spec["params"])).render, executor="ray")
    report: dict = {}
    run("started", rows, config, Path(spec["started"]), report, workers=2)
    report["ray_running_after_started"] = ray.is_initialized()
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        kill, stop = {}, threading.Event()
        killer = threading.Thread(target=kill_first_object_task, args=(kill, stop), daemon=True)
        killer.start()
        run("killed", rows, config, Path(spec["killed"]), report)
        stop.set()
        killer.join()
        report["kill"] = kill
        run("part", rows, config, Path(spec["part"]), report, part=(1, 2))
        cuda = dataclasses.replace(config, backend="blender", blender=BlenderConfig(engine="cycles", samples=1,
                                                                                  device="cuda"))
        try:  # last: the failed run cancels its other tasks
            render_index(rows[:2], cuda, Path(spec["cuda"]), progress=False)
        except RenderError as err:
            report["cuda_error"] = str(err)
    finally:
        ray.shutdown()
    report["messages"] = messages.lines
    Path(report_path).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
