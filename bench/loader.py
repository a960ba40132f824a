"""Loader throughput: packed shards against folders of PNG files, same pairs, same processing.

    python -m bench.loader [--views data/views] [--size 224] [--workers 0 2] [--out metrics/bench_loader.json]

Packs the training split of ``--views`` (the render output; synthetic 256 px views when
there is none) with the default split/pack params into a scratch folder, then measures
pairs/s through the full training loader (decode, crop, in-plane turn and background at
p = 0.5, uint8 tensors as the model takes them, collate into batches) for three sources of the same pairs:

- ``shards``: the packed Arrow shards, memory-mapped (``pipeline.pairs.loader.PairDataset``);
- ``png_folder_render``: the baseline: a folder holding the render's own PNG files, one
  file per image (``<object>/<view>_rgb.png`` and ``_mask.png``), read with open/read and
  decoded with the same OpenCV calls; the same ``prepare_view`` then crops the full image;
- ``png_folder_crops``: the exact view bytes the shards hold (LZ4 by default), one file per view: isolates
  the container (mapping vs a file per image) from what pack stores.

All three share the sampler order, the perturbations (drawn from (seed, epoch, index)),
batch size and worker count; each figure is the median of ``--rounds`` timed runs, the
runs interleaved so that load from other processes hits every source alike. Beside the
wall-clock rate, the 0-worker runs give CPU ms per pair (one core's cost, which the
neighbours' load on a shared machine does not change). A per-step breakdown (single
process, one thread) says where a sample's time goes.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, default_collate

ROOT = Path(__file__).resolve().parents[1]

from pipeline.pairs import augment as aug
from pipeline.pairs.loader import PairDataset, PairSampler
from pipeline.pairs.packing import ViewSource, pack
from pipeline.params import PackConfig, SplitConfig
from pipeline.pairs.shards import decode_view
from pipeline.meshsets.splits import make_split, write_split
from sacpose.image_geometry import crop_transform, mask_outline, warp
from sacpose.preprocess import composite, fold_inplane, prepare_view, to_tensor


class Timed:
    """Adds each sample's process id and that process's CPU clock, to cost the worker side."""

    def __getitem__(self, key):
        sample = super().__getitem__(key)
        sample["pid"], sample["cpu_s"] = os.getpid(), time.process_time()
        return sample


class TimedShards(Timed, PairDataset):
    """The shards loader itself, timed."""


class RenderFolderPairs(Timed, PairDataset):
    """Baseline: the same pairs read from the render's PNG files, one file per image."""

    def __init__(self, folder: Path, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.folder = folder

    def view_files(self, view: int) -> tuple[Path, Path]:
        object_id, number = self.view_key[view]
        return (self.folder / object_id / f"{number:03d}_rgb.png", self.folder / object_id / f"{number:03d}_mask.png")

    def _image(self, view, perturbation):
        rgb_path, mask_path = self.view_files(view)
        with open(rgb_path, "rb") as handle:
            bgr = cv2.imdecode(np.frombuffer(handle.read(), np.uint8), cv2.IMREAD_COLOR)
        with open(mask_path, "rb") as handle:
            mask = cv2.imdecode(np.frombuffer(handle.read(), np.uint8), cv2.IMREAD_GRAYSCALE)
        b, g, r = cv2.split(bgr)
        rgba = cv2.merge([r, g, b, mask])
        background = aug.make_background(perturbation.bg_kind, perturbation.bg_seed, self.image_size,
                                         self._process_state()["backgrounds"])
        image, image_mask, _ = prepare_view(rgba, self.image_size, None, perturbation.theta_deg, background, uint8=True,
                                            principal_point=tuple(self.view_principal[view]))
        return image, image_mask, fold_inplane(self.view_R[view], perturbation.theta_deg), 0.0, None  # no canonical turn, no points


class CropFolderPairs(Timed, PairDataset):
    """The shards' own view bytes (LZ4 or PNG), one file per view: only the container differs from ``shards``."""

    def __init__(self, folder: Path, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.folder = folder

    def view_bytes(self, view):
        object_id, number = self.view_key[view]
        with open(self.folder / object_id / f"{number:03d}.png", "rb") as handle:
            return np.frombuffer(handle.read(), np.uint8)


def view_keys(dataset: PairDataset) -> list[tuple[str, int]]:
    """(object_id, view number) of every global view index of ``dataset``."""
    keys = [None] * len(dataset.view_shard)
    for i, object_id in enumerate(dataset.pairs["object_id"]):
        keys[dataset.pairs["query"][i]] = (object_id, int(dataset.pairs["query_view"][i]))
        keys[dataset.pairs["ref"][i]] = (object_id, int(dataset.pairs["ref_view"][i]))
    return keys


def write_folders(dataset: PairDataset, source: ViewSource, work: Path) -> dict[str, Path]:
    render_dir, crop_dir = work / "png_render", work / "png_crops"
    by_object = defaultdict(dict)
    for key in dataset.view_key:
        by_object[key[0]][key[1]] = None
    for object_id, numbers in by_object.items():
        (render_dir / object_id).mkdir(parents=True, exist_ok=True)
        (crop_dir / object_id).mkdir(parents=True, exist_ok=True)
        for record in source.get(object_id):
            if record["view"] in numbers:
                (render_dir / object_id / f"{record['view']:03d}_rgb.png").write_bytes(record["rgb_png"])
                (render_dir / object_id / f"{record['view']:03d}_mask.png").write_bytes(record["mask_png"])
    for view, (object_id, number) in enumerate(dataset.view_key):
        (crop_dir / object_id / f"{number:03d}.png").write_bytes(dataset.view_bytes(view).tobytes())
    return {"png_folder_render": render_dir, "png_folder_crops": crop_dir}


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def measure(dataset: PairDataset, workers: int, batch_size: int, pairs: int, epoch: int) -> dict[str, float]:
    """Wall pairs/s and CPU ms per pair over at least ``pairs`` pairs, timed from the first batch.

    A fresh DataLoader per run whose workers are shut down before returning, so no run's
    prefetching overlaps the next one's timing. CPU time is what the neighbours' load on a
    shared machine does not change: the main process's own (all of a pair with 0 workers;
    receiving batches with workers), and each worker's, from the CPU clock its samples carry
    (decode to collate into shared memory).
    """
    sampler = PairSampler(len(dataset), shuffle=True, seed=0)
    loader = DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                        multiprocessing_context="spawn" if workers else None)  # as make_loader does
    done = 0
    sampler.set_epoch(epoch)
    iterator = iter(loader)
    next(iterator)
    clocks: dict[int, list[float]] = defaultdict(list)
    start, cpu = time.perf_counter(), time.process_time()
    while done < pairs:
        try:
            batch = next(iterator)
        except StopIteration:
            epoch += 1
            sampler.set_epoch(epoch)
            iterator = iter(loader)
            continue
        done += len(batch["pair_id"])
        for pid, clock in zip(batch["pid"].tolist(), batch["cpu_s"].tolist()):
            clocks[pid].append(clock)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    del iterator  # shuts the workers down
    result = {"pairs_per_s": done / elapsed, "main_cpu_ms": cpu * 1e3 / done}
    if workers:
        spent = sum(max(c) - min(c) for c in clocks.values())
        result["worker_cpu_ms"] = spent * 1e3 / sum(len(c) - 1 for c in clocks.values())
    return result


def breakdown(dataset: PairDataset, samples: int, batch_size: int, render_dataset: RenderFolderPairs) -> dict:
    """ms per pair of each step, single process, one OpenCV thread (both images of a pair)."""
    steps: dict[str, float] = defaultdict(float)
    clock = time.perf_counter
    S = dataset.image_size

    def tick(name, start):
        now = clock()
        steps[name] += now - start
        return now

    for index in range(samples):
        t = clock()
        perturbations = dataset.perturbations(index, 0)
        t = tick("draw perturbations", t)
        for side, p in zip(("query", "ref"), perturbations):
            view = int(dataset.pairs[side][index])
            data = dataset.view_bytes(view)
            t = tick("read bytes (mmap slice)", t)
            rgba = decode_view(data)
            t = tick("decode (RGBA crop, pack.image_codec)", t)
            outline = dataset.view_outline[dataset.view_outline_start[view]:dataset.view_outline_start[view + 1]]
            transform = crop_transform(outline, S, int(dataset.view_size[view]), p.theta_deg,
                                       tuple(dataset.view_principal[view]))
            t = tick("square box from stored outline", t)
            warped = warp(rgba, transform, S, (dataset.view_x0[view], dataset.view_y0[view]))
            t = tick("warp (turn + crop + resize)", t)
            background = aug.make_background(p.bg_kind, p.bg_seed, S)
            t = tick("background synthesis", t)
            image, alpha = composite(warped, background, uint8=True)
            torch.from_numpy(image)
            t = tick("paste background", t)
            to_tensor(alpha, uint8=True)
            fold_inplane(dataset.view_R[view], p.theta_deg)
            t = tick("mask tensor + fold R", t)
    batch = [dataset[(0, i)] for i in range(batch_size)]
    start = clock()
    for _ in range(max(samples // batch_size, 1)):
        default_collate(batch)
    steps["collate"] = (clock() - start) / max(samples // batch_size, 1) / batch_size * samples
    start = clock()
    for index in range(samples):
        dataset[(0, index)]
    steps_total = (clock() - start) * 1e3 / samples + steps["collate"] * 1e3 / samples
    shard = {k: round(v * 1e3 / samples, 4) for k, v in steps.items()}
    shard["python overhead (rest)"] = round(max(steps_total - sum(shard.values()), 0.0), 4)
    shard["total (measured __getitem__ + collate)"] = round(steps_total, 4)

    # the baseline's own steps: two files and two decodes of the full render, outline on the full mask
    base: dict[str, float] = defaultdict(float)
    for index in range(samples):
        for side in ("query", "ref"):
            view = int(dataset.pairs[side][index])
            rgb_path, mask_path = render_dataset.view_files(view)
            t = clock()
            with open(rgb_path, "rb") as handle:
                rgb_bytes = handle.read()
            with open(mask_path, "rb") as handle:
                mask_bytes = handle.read()
            t = tick_into(base, "read 2 files", t)
            bgr = cv2.imdecode(np.frombuffer(rgb_bytes, np.uint8), cv2.IMREAD_COLOR)
            mask = cv2.imdecode(np.frombuffer(mask_bytes, np.uint8), cv2.IMREAD_GRAYSCALE)
            t = tick_into(base, "PNG decode (full RGB + mask)", t)
            b, g, r = cv2.split(bgr)
            rgba = cv2.merge([r, g, b, mask])
            t = tick_into(base, "merge to RGBA", t)
            mask_outline(mask)
            tick_into(base, "mask outline (full mask)", t)
    start = clock()
    for index in range(samples):
        render_dataset[(0, index)]
    base_total = (clock() - start) * 1e3 / samples
    baseline = {k: round(v * 1e3 / samples, 4) for k, v in base.items()}
    baseline["total (measured __getitem__)"] = round(base_total, 4)
    return {"shards": shard, "png_folder_render": baseline}


def tick_into(steps, name, start):
    now = time.perf_counter()
    steps[name] += now - start
    return now


def prepare_data(views: Path, work: Path, synthetic_objects: int = 48) -> tuple[Path, str]:
    source_kind = "render output " + str(views)
    if not (views / "manifest.json").is_file():
        from tests.synthetic_views import write_views
        views = work / "views"
        per_category = max(2, synthetic_objects // 6)  # two at least: the split holds some out of each
        objects = {f"{c}_{i:04d}": c for c in ("a", "b", "c", "d", "e", "f") for i in range(per_category)}
        write_views(views, objects, n_views=12, size=256)
        source_kind = "synthetic 256 px views (no render output found)"
    source = ViewSource.open(views)
    categories = {}
    for object_id in source.rows:
        categories[object_id] = source.get(object_id)[0]["category"]
    rows = [{"object_id": o, "category": c, "status": "ok"} for o, c in sorted(categories.items())]
    write_split(make_split(rows, SplitConfig()), work / "split.json")
    pack(views, work / "split.json", PackConfig(), work / "shards")
    return views, source_kind


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=Path, default=Path("data/views"))
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--pairs", type=int, default=1600, help="pairs per timed run")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--breakdown-samples", type=int, default=300)
    parser.add_argument("--synthetic-objects", type=int, default=48,
                        help="objects of the synthetic views made when --views holds no render output")
    parser.add_argument("--out", type=Path, default=Path("metrics/bench_loader.json"))
    args = parser.parse_args(argv)
    # One thread per process for every source: workers get one from the DataLoader anyway, and in
    # the main process (0 workers) OpenMP/OpenCV threads spinning on a shared 2-core machine would
    # measure the neighbours' load instead of the loader.
    torch.set_num_threads(1)
    cv2.setNumThreads(1)

    load_before = os.getloadavg()
    work = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    try:
        views, source_kind = prepare_data(args.views, work, args.synthetic_objects)
        split_dir = work / "shards" / "train"
        datasets = {"shards": TimedShards(split_dir, args.size, seed=0)}
        datasets["shards"].view_key = view_keys(datasets["shards"])
        folders = write_folders(datasets["shards"], ViewSource.open(views), work)
        datasets["png_folder_render"] = RenderFolderPairs(folders["png_folder_render"], split_dir, args.size, seed=0)
        datasets["png_folder_crops"] = CropFolderPairs(folders["png_folder_crops"], split_dir, args.size, seed=0)
        for dataset in datasets.values():
            dataset.view_key = datasets["shards"].view_key
        # the same pairs, the same perturbations, the same pixels
        sample = {name: d[(0, 7)] for name, d in datasets.items()}
        for name in ("png_folder_render", "png_folder_crops"):
            assert torch.equal(sample[name]["query"], sample["shards"]["query"]), name
            assert torch.equal(sample[name]["dR"], sample["shards"]["dR"]), name

        runs = defaultdict(list)
        for round_ in range(args.rounds):
            for name, dataset in datasets.items():
                for workers in args.workers:
                    run = measure(dataset, workers, args.batch, args.pairs, epoch=round_)
                    runs[(name, workers)].append(run)
                    print(f"round {round_}: {name:18s} workers={workers}: {run['pairs_per_s']:7.1f} pairs/s, CPU ms/pair "
                          f"main {run['main_cpu_ms']:.2f} workers {run.get('worker_cpu_ms', 0):.2f} "
                          f"(load {os.getloadavg()[0]:.1f})", flush=True)

        def median(key, what):
            return statistics.median(r[what] for r in runs[key])

        results = {}
        for name in datasets:
            results[name] = {}
            for w in args.workers:
                entry = {"pairs_per_s": round(median((name, w), "pairs_per_s"), 1),
                         "runs": [round(r["pairs_per_s"], 1) for r in runs[(name, w)]],
                         "cpu_ms_per_pair_main": round(median((name, w), "main_cpu_ms"), 3)}
                cost = median((name, w), "main_cpu_ms")
                if w:
                    entry["cpu_ms_per_pair_workers"] = round(median((name, w), "worker_cpu_ms"), 3)
                    cost += median((name, w), "worker_cpu_ms")
                # what this many processes could do with a core each (at most os.cpu_count() cores)
                entry["pairs_per_s_if_cores_were_free"] = round(1e3 * min(max(w, 1), os.cpu_count()) / cost, 1)
                results[name][str(w)] = entry
        rate = {k: median(k, "pairs_per_s") for k in runs}
        ratios = {f"shards_vs_{name}": {str(w): round(rate[("shards", w)] / rate[(name, w)], 2) for w in args.workers}
                  for name in ("png_folder_render", "png_folder_crops")}
        for name in ("png_folder_render", "png_folder_crops"):
            free = "pairs_per_s_if_cores_were_free"
            ratios[f"shards_vs_{name}_cpu_per_pair"] = {
                str(w): round(results["shards"][str(w)][free] / results[name][str(w)][free], 2) for w in args.workers}
        if len(args.workers) > 1:
            lo, hi = min(args.workers), max(args.workers)
            ratios[f"shards_{hi}_workers_vs_{lo}"] = round(rate[("shards", hi)] / rate[("shards", lo)], 2)
        best_workers = max(args.workers)
        ratio_render = ratios["shards_vs_png_folder_render"][str(best_workers)]
        parts = breakdown(datasets["shards"], args.breakdown_samples, args.batch, datasets["png_folder_render"])
        manifest = json.loads((split_dir / "manifest.json").read_text())
        report = {
            "what": "pairs/s through the full training loader (decode, crop, turn/background at p=0.5, uint8, "
                    "collate), median of interleaved rounds; baselines read the same pairs with the same code. "
                    "pairs_per_s_if_cores_were_free = cores used / measured CPU time per pair (main + workers): "
                    "the rate without the neighbours' load, an estimate",
            "machine": {"cpus": os.cpu_count(), "load_avg_before": [round(x, 2) for x in load_before],
                        "load_avg_after": [round(x, 2) for x in os.getloadavg()], "python": platform.python_version(),
                        "torch": torch.__version__, "opencv": cv2.__version__,
                        "threads_per_process": 1,
                        "note": "2 cores shared with other users: figures move with their load"},
            "data": {"source": source_kind, "split": "train", "pairs": len(datasets["shards"]),
                     "views": manifest["counts"]["views"], "render_image_size": int(datasets["shards"].view_size[0]),
                     "image_size": args.size,
                     "bytes": {"shards": manifest["counts"]["bytes"],
                               "png_folder_render": folder_bytes(folders["png_folder_render"]),
                               "png_folder_crops": folder_bytes(folders["png_folder_crops"])}},
            "settings": {"batch_size": args.batch, "pairs_per_run": args.pairs, "rounds": args.rounds,
                         "workers": args.workers, "augment": "inplane_p=0.5, background_p=0.5"},
            "pairs_per_s": results,
            "ratios": ratios,
            "targets": {
                "shards_pairs_per_s_with_2_workers": {
                    "target": 500, "measured": results["shards"].get("2", {}).get("pairs_per_s"),
                    "if_cores_were_free": results["shards"].get("2", {}).get("pairs_per_s_if_cores_were_free"),
                    "met": rate.get(("shards", 2), 0) >= 500},
                "shards_vs_png_folder_render": {
                    "target": 1.5, "workers": best_workers, "measured": ratio_render,
                    "cpu_per_pair": ratios["shards_vs_png_folder_render_cpu_per_pair"][str(best_workers)],
                    "met": ratio_render >= 1.5}},
            "breakdown_ms_per_pair": parts,
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({"pairs_per_s": report["pairs_per_s"], "ratios": ratios}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
