"""Who runs the render stage's per-object work: processes on this machine, or a Ray cluster.

Both executors keep one renderer per process for its whole life (a GL context or a bpy
scene is expensive to start) and render an object with :func:`pipeline.rendering.units.render_shard`,
so their shards are byte-identical; the unit of work, its key and the resume rule are
those of :mod:`pipeline.rendering.units`, the shard format that of :mod:`pipeline.rendering.views`.

- ``pool`` (:func:`run_pool`): ``workers`` spawned processes fed through pipes. Each writes
  its own objects' shards (atomically). A worker that dies is replaced and its object
  retried, then rejected with the exit status.
- ``ray`` (:func:`run_ray`): one Ray task per object on a local or joined Ray cluster. A
  task returns the shard's bytes and the driver writes them, so a task whose worker dies
  (Ray retries it, ``render.ray_max_retries`` times) can never leave a shard written twice
  or half: only the driver writes, once per object, through a temporary file and a rename.
  Meshes must be readable at the same paths on every node; outputs exist only where the
  driver runs.
"""
from __future__ import annotations

import dataclasses
import logging
import multiprocessing as mp
import os
import time
from collections import defaultdict
from dataclasses import dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from pipeline.rendering.tasks import RenderError, RunSummary
from pipeline.rendering.tasks import ObjectResult, ObjectTask
from pipeline.rendering.units import render_object, render_shard, write_reject, write_result
from render.backends import make_renderer
from render.config import RenderConfig
from pipeline.rendering.tasks import worker_name

log = logging.getLogger(__name__)


# --- one renderer per process (both executors) ---------------------------------------------

def _load_mesh_function():
    from pipeline.meshsets.loading import load_normalized_parts
    return load_normalized_parts


def _worker_threads(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def start_renderer(config: RenderConfig, threads: int):
    """A warm renderer hosted in this (dedicated) process, using ``threads`` threads."""
    os.environ["LP_NUM_THREADS"] = str(threads)  # llvmpipe (software GL) threads, before GL loads
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")  # a Ray worker may not inherit the stage's env
    if config.backend == "blender":
        blender = config.blender
        if blender.threads == 0:
            blender = dataclasses.replace(blender, threads=threads)
        renderer = make_renderer(dataclasses.replace(config, blender=blender), isolate=False)
    else:
        renderer = make_renderer(config)
    _warm_up(renderer, config)
    return renderer


def _warm_up(renderer, config: RenderConfig) -> None:
    """Render a tetrahedron once, so shader compilation (slow on llvmpipe) counts as start-up."""
    import trimesh

    from render.camera import make_camera
    from render.lighting import DEFAULT_LIGHTING

    mesh = trimesh.creation.icosphere(subdivisions=0, radius=0.5)
    renderer.render(mesh, [make_camera(np.array([0.0, -2.0, 0.5]), config.image_size, config.hfov_deg)],
                    DEFAULT_LIGHTING)
    for key in list(renderer.timings):
        renderer.timings[key] = 0.0


def _note_device(summary: RunSummary, device: str, worker: str) -> None:
    """Count the workers per device and log each device the first time it is seen."""
    if not device:
        return
    if device not in summary.devices:
        log.info("render device: %s (worker %s)", device, worker)
    summary.devices[device] = summary.devices.get(device, 0) + 1


# --- the process pool ----------------------------------------------------------------------

def _worker_main(conn, config: RenderConfig, out_dir: str, threads: int) -> None:
    """One render process: a renderer for its whole life, one object per request."""
    if config.backend == "views_release":  # imports Zero123 renders: no renderer to start
        from pipeline.formats.views_release import import_worker_main
        return import_worker_main(conn, config, out_dir, threads)
    try:
        renderer = start_renderer(config, threads)
    except Exception as err:  # noqa: BLE001 - the whole stage cannot run: say why
        conn.send(("fatal", f"{type(err).__name__}: {err}"))
        return
    load_mesh = _load_mesh_function()
    name = worker_name()
    conn.send(("ready", (getattr(renderer, "device", ""), name)))
    try:
        while True:
            task = conn.recv()
            if task is None:
                break
            result = render_object(renderer, task, config, Path(out_dir), load_mesh)
            result.worker = name
            conn.send(("result", result))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        renderer.close()


@dataclass
class _Worker:
    process: Any
    conn: Any
    task: ObjectTask | None = None
    ready: bool = False


def run_pool(tasks: Sequence[ObjectTask], config: RenderConfig, out_dir: Path, workers: int,
             progress: bool = True, max_crashes: int = 2) -> RunSummary:
    """Render ``tasks`` with ``workers`` processes; a worker that dies is replaced and its
    object retried, then rejected after ``max_crashes`` crashes with the exit status."""
    summary = RunSummary(workers=workers, executor="pool")
    if not tasks:
        return summary
    context = mp.get_context("spawn")  # GL contexts and bpy do not survive fork
    threads = _worker_threads(workers)
    pending = list(reversed(tasks))  # pop() from the end: object-id order
    crashes: dict[str, int] = defaultdict(int)
    pool: list[_Worker] = []

    def start_worker() -> _Worker:
        parent, child = context.Pipe()
        process = context.Process(target=_worker_main, args=(child, config, str(out_dir), threads),
                                  name="render-worker", daemon=True)
        process.start()
        child.close()
        worker = _Worker(process, parent)
        pool.append(worker)
        return worker

    start = time.perf_counter()
    for _ in range(min(workers, len(tasks))):
        start_worker()
    bar = tqdm(total=len(tasks), desc=f"render ({config.backend})", unit="obj", disable=not progress,
               dynamic_ncols=True)
    finished = 0
    try:
        while finished < len(tasks):
            if not pool:
                raise RenderError("every render worker exited")
            ready = wait([w.conn for w in pool] + [w.process.sentinel for w in pool])
            for worker in list(pool):
                if worker.conn in ready or worker.conn.poll():
                    try:
                        kind, payload = worker.conn.recv()
                    except (EOFError, ConnectionError):
                        kind, payload = "died", None
                else:
                    kind, payload = ("died", None) if worker.process.sentinel in ready else (None, None)
                if kind is None:
                    continue
                if kind == "fatal":
                    raise RenderError(f"render worker could not start: {payload}")
                if kind == "died":
                    worker.process.join(timeout=5)
                    pool.remove(worker)
                    code = worker.process.exitcode
                    if worker.task is None:
                        if not worker.ready:
                            raise RenderError(f"render worker died while starting (exit code {code})")
                    else:
                        task = worker.task
                        crashes[task.object_id] += 1
                        how = f"worker crashed (exit code {code}) while rendering"
                        log.warning("%s: %s (crash %d of %d)", task.object_id, how, crashes[task.object_id],
                                    max_crashes)
                        if crashes[task.object_id] >= max_crashes:
                            write_reject(out_dir, task, how)
                            summary.rejected += 1
                            summary.rejects.append((task.object_id, how))
                            finished += 1
                            bar.update(1)
                        else:
                            pending.append(task)
                    if pending:
                        start_worker()
                    continue
                if kind == "ready":
                    worker.ready = True
                    summary.startup = max(summary.startup, time.perf_counter() - start)
                    _note_device(summary, *payload)
                elif kind == "result":
                    worker.task = None
                    finished += 1
                    bar.update(1)
                    summary.add(payload)
                    elapsed = time.perf_counter() - start
                    bar.set_postfix_str(f"{summary.views / elapsed:.1f} views/s", refresh=False)
                if worker.task is None:
                    if pending:
                        worker.task = pending.pop()
                        worker.conn.send(worker.task)
                    else:
                        worker.conn.send(None)
    finally:
        bar.close()
        for worker in pool:
            try:
                worker.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for worker in pool:
            worker.process.join(timeout=30)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
    summary.seconds = time.perf_counter() - start
    return summary


# --- Ray -----------------------------------------------------------------------------------

# The renderer of this Ray worker process and the config it was made for: Ray reuses a
# worker process for many tasks, so only its first task pays for the GL context or bpy.
_RAY_RENDERER: tuple[RenderConfig, Any] | None = None


def _ray_renderer(config: RenderConfig):
    global _RAY_RENDERER
    if _RAY_RENDERER is None or _RAY_RENDERER[0] != config:
        if _RAY_RENDERER is not None:
            _RAY_RENDERER[1].close()
            _RAY_RENDERER = None
        threads = max(1, int(round(config.ray_cpus_per_task)))
        _RAY_RENDERER = (config, start_renderer(config, threads))
    return _RAY_RENDERER[1]


def render_task(config: RenderConfig, task: ObjectTask) -> tuple[ObjectResult, bytes | None, str]:
    """The body of one Ray task: (result, shard bytes or None, the renderer's device)."""
    import ray

    try:
        renderer = _ray_renderer(config)
    except Exception as err:  # a renderer that cannot start fails the run, as in the pool
        raise RenderError(f"render worker could not start: {type(err).__name__}: {err}") from err
    result, data = render_shard(renderer, task, config, _load_mesh_function())
    result.worker = f"{ray.util.get_node_ip_address()}:{os.getpid()}"
    return result, data, getattr(renderer, "device", "")


def _import_ray():
    try:
        import ray
    except ImportError:
        raise RenderError("render.executor: ray needs the ray package "
                          "(pip install -c constraints.txt -e '.[ray]')") from None
    return ray


def connect_ray(config: RenderConfig, local_cpus: int) -> bool:
    """Join ``render.ray_address`` or start a local Ray; True when this call connected
    (so the caller disconnects), False when this process was connected already."""
    ray = _import_ray()
    if ray.is_initialized():
        return False
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # Ray may not report usage anywhere
    try:
        if config.ray_address is None:
            ray.init(num_cpus=local_cpus, include_dashboard=False)
        else:
            ray.init(address=config.ray_address)
    except (ConnectionError, RuntimeError, ValueError) as err:
        where = config.ray_address or "a local Ray"
        raise RenderError(f"render.ray_address: could not connect to {where}: {err}") from err
    return True


def cluster_slots(config: RenderConfig) -> int:
    """How many object tasks the cluster runs at once; logs the cluster's size."""
    import ray

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    resources = ray.cluster_resources()
    cpus, gpus = resources.get("CPU", 0.0), resources.get("GPU", 0.0)
    slots = int(cpus // config.ray_cpus_per_task)
    if config.ray_gpus_per_task > 0:
        slots = min(slots, int(gpus // config.ray_gpus_per_task))
    log.info("ray cluster: %d node(s), %g CPUs, %g GPUs; %d object task(s) at a time (%g CPU, %g GPU each)",
             len(nodes), cpus, gpus, slots, config.ray_cpus_per_task, config.ray_gpus_per_task)
    if slots < 1:
        raise RenderError(f"ray cluster has {cpus:g} CPUs and {gpus:g} GPUs: too few for one task of "
                          f"render.ray_cpus_per_task={config.ray_cpus_per_task:g}, "
                          f"render.ray_gpus_per_task={config.ray_gpus_per_task:g}")
    return slots


def run_ray(tasks: Sequence[ObjectTask], config: RenderConfig, out_dir: Path, local_cpus: int,
            progress: bool = True) -> RunSummary:
    """Render ``tasks`` as Ray tasks, one per object, and write their shards here.

    ``local_cpus``: the CPUs of a local Ray this starts (``render.ray_address: null``).
    A task whose worker died more than ``render.ray_max_retries`` times is a reject.
    """
    summary = RunSummary(executor="ray")
    if not tasks:
        return summary
    ray = _import_ray()
    start = time.perf_counter()
    connected = connect_ray(config, local_cpus)
    summary.startup = time.perf_counter() - start
    bar = None
    in_flight: dict[Any, ObjectTask] = {}
    workers_seen: set[str] = set()
    try:
        summary.workers = cluster_slots(config)
        remote = ray.remote(render_task)
        options = {"num_cpus": config.ray_cpus_per_task, "num_gpus": config.ray_gpus_per_task,
                   "max_retries": config.ray_max_retries, "retry_exceptions": False}
        config_ref = ray.put(config)
        queue = list(reversed(tasks))  # pop() from the end: object-id order
        limit = max(4, 2 * summary.workers)  # enough queued to keep every slot busy, not the whole set

        def submit() -> None:
            task = queue.pop()
            # The task's name is the object: `ray list tasks`, the dashboard and the process title show it.
            in_flight[remote.options(name=f"render:{task.object_id}", **options).remote(config_ref, task)] = task

        while queue and len(in_flight) < limit:
            submit()
        bar = tqdm(total=len(tasks), desc=f"render ({config.backend}, ray)", unit="obj", disable=not progress,
                   dynamic_ncols=True)
        while in_flight:
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                task = in_flight.pop(ref)
                result, device = _finish(ray, ref, task, out_dir, summary, config)
                if result is not None and result.worker not in workers_seen:
                    workers_seen.add(result.worker)
                    _note_device(summary, device, result.worker)
                bar.update(1)
                bar.set_postfix_str(f"{summary.views / (time.perf_counter() - start):.1f} views/s", refresh=False)
                if queue:
                    submit()
    finally:
        if bar is not None:
            bar.close()
        for ref in in_flight:  # interrupted: nothing of these was written; a rerun renders them
            ray.cancel(ref, force=True)
        if connected:
            ray.shutdown()
    summary.seconds = time.perf_counter() - start
    return summary


def _finish(ray, ref, task: ObjectTask, out_dir: Path, summary: RunSummary,
            config: RenderConfig) -> tuple[ObjectResult | None, str]:
    """Write one finished task's shard (or reject) and count it: (its result, its device)."""
    try:
        result, data, device = ray.get(ref)
    except ray.exceptions.RayTaskError as err:  # the task raised: only a renderer that cannot start does
        cause = err.cause if isinstance(err.cause, Exception) else err
        raise RenderError(str(cause).splitlines()[0] if str(cause) else repr(cause)) from err
    except ray.exceptions.RayError as err:  # the worker or its node died on every try
        how = (f"Ray worker died while rendering, {config.ray_max_retries + 1} time(s) "
               f"({type(err).__name__})")
        log.warning("%s: %s", task.object_id, how)
        write_reject(out_dir, task, how)
        summary.rejected += 1
        summary.rejects.append((task.object_id, how))
        return None, ""
    write_result(out_dir, task, result, data)
    summary.add(result)
    return result, device
