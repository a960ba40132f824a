"""The training and evaluation data loader: a torch Dataset over packed shards.

One sample is one query/reference pair, returned as the model's batch contract::

    query, ref            (3, S, S) uint8 in 0..255   S = model.image_size
    query_mask, ref_mask  (1, S, S) uint8 in {0, 1}

uint8, not float: a quarter of the bytes through worker queues, collate and the copy to the
device; the model converts on its device (``sacpose.preprocess.image_to_float``).
    dR                    (3, 3) float32, R_ref' @ R_query'^T after the in-plane turns
    query_canonical_deg, ref_canonical_deg (float): turn applied beyond the perturbation (0 unless canonical)
    query_points, ref_points (G^2, 3) float32, query_points_weight, ref_points_weight (G^2,):
                          only with ``points_grid=G``: each input patch's object-centred surface point in
                          its camera's (turned) axes and its object coverage, from the rendered depth
                          (``sacpose.preprocess.patch_surface_points``; weight 0 where no depth was packed)
    pair_id (int), object_id (str), category (str)

``canonical=True`` (``model.canonical_inplane``) turns each image on to its canonical
in-plane pose with ``sacpose.preprocess.CanonicalTurn``, the transform ``sacpose.predict``
applies: the turn is measured on the image as given (the stored view turned by its
perturbation, as a rolled camera would have recorded it), and folded into dR too;
``CanonicalTurn.unfold`` maps a prediction back to the images as given.

Each image: decode the stored RGBA crop, turn it in-plane about the principal point, crop
the square box around the (turned) mask, resize to S keeping the aspect and pad, paste the
background behind the mask (``sacpose.preprocess``). Perturbations: with ``augment=True``
(the default for train) both images draw a fresh turn (p = ``inplane_p``) and background
(p = ``background_p``) from (seed, epoch, index); otherwise the ones fixed in the shard by
pack (test/val: reference turned, both backgrounds pasted; train shards: none).

Processes: the views files are memory-mapped lazily, once per process (a DataLoader worker
opens its own mapping, never one inherited from its parent), and only the small pair
and pose arrays are copied into the Dataset. Distributed training: :class:`PairSampler`
gives rank k the permutation entries k, k + world, ..., so ranks are disjoint and every
pair is seen exactly once per epoch across ranks (ranks may differ by one sample: use
``torch.distributed.algorithms.Join`` or drop the last step). The sampler yields
(epoch, index) keys, so the augmentation epoch also reaches persistent workers.
"""
from __future__ import annotations

import functools
import itertools
import os
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, get_worker_info

from pipeline.pairs import augment as aug
from pipeline.pairs.shards import binary_column, decode_png, decode_view, open_table, read_manifest, verify_split
from pipeline.pairs.shards import decode_depth_crop
from sacpose.geometry import angular_error_deg
from sacpose.image_geometry import turn_image
from sacpose.preprocess import CanonicalTurn, fold_inplane, patch_surface_points, prepare_view


CANONICAL = CanonicalTurn()  # the transform of model.canonical_inplane, as sacpose.predict applies it


class PairDataset(Dataset):
    """Pairs of one packed split (``data/shards/<split>``) as model inputs of side ``image_size``."""

    def __init__(self, split_dir: str | Path, image_size: int, augment: bool | None = None, seed: int = 0,
                 inplane_p: float = 0.5, background_p: float = 0.5, verify: bool = True, canonical: bool = False,
                 points_grid: int = 0, residual_turn_p: float = 0.0, residual_turn_deg: float = 180.0):
        self.split_dir = Path(split_dir)
        manifest = verify_split(self.split_dir) if verify else read_manifest(self.split_dir)
        self.split = manifest["split"]
        self.image_size = int(image_size)
        self.augment = self.split == "train" if augment is None else bool(augment)
        self.seed, self.inplane_p, self.background_p = seed, inplane_p, background_p
        self.canonical = bool(canonical)
        self.residual_turn_p, self.residual_turn_deg = float(residual_turn_p), float(residual_turn_deg)
        self.points_grid = int(points_grid)
        if self.points_grid and self.image_size % self.points_grid:
            raise ValueError(f"points_grid={points_grid} must divide image_size={image_size}")
        self.epoch = 0
        self.shards = [shard["views"] for shard in manifest["shards"]]
        self.backgrounds = manifest.get("backgrounds")
        self.kinds = (aug.IMAGE,) if self.backgrounds else aug.SYNTHETIC_KINDS

        # Small per-view and per-pair arrays, copied (fork- and pickle-safe); images stay mapped.
        views, self.pairs = _read_index(self.split_dir, manifest)
        self.view_shard, self.view_row = views["shard"], views["row"]  # where a global view index lives
        self.view_x0, self.view_y0, self.view_size = views["x0"], views["y0"], views["image_size"]
        self.view_R, self.view_principal = views["R"], views["principal"]  # (V, 3, 3), (V, 2)
        self.view_K, self.view_cam_pos = views["K"], views["cam_pos"]  # (V, 3, 3), (V, 3)
        self.view_outline, self.view_outline_start = views["outline"], views["outline_start"]  # (N, 2), (V + 1,)
        self._mapped: dict | None = None  # per-process state, see _process_state
        self._pid = None

    # --- per-process memory mappings --------------------------------------------------------

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_mapped"], state["_pid"] = None, None  # never ship mappings between processes
        return state

    def _process_state(self) -> dict:
        """This process's mappings, opened on first use (size, schema and rows checked again)."""
        if self._mapped is None or self._pid != os.getpid():
            if get_worker_info() is not None:
                cv2.setNumThreads(1)  # one decode per worker; worker-level parallelism is the DataLoader's
            columns = []
            for entry in self.shards:
                table = open_table(self.split_dir, entry, "views")
                columns.append(binary_column(table, "rgba") + binary_column(table, "depth") + (table,))  # the table owns the map
            images = ()
            if self.backgrounds:
                table = open_table(self.split_dir, self.backgrounds, "backgrounds")
                images = _LazyImages(*binary_column(table, "png"), table)
            self._mapped, self._pid = {"columns": columns, "backgrounds": images}, os.getpid()
        return self._mapped

    def view_bytes(self, view: int) -> np.ndarray:
        """The stored, encoded crop of global view ``view``: an LZ4 frame of raw RGBA or a PNG, as
        ``pack.image_codec`` wrote it (a uint8 view into the mapping; ``shards.decode_view`` reads both)."""
        offsets, data = self._process_state()["columns"][self.view_shard[view]][:2]
        row = self.view_row[view]
        return data[offsets[row]:offsets[row + 1]]

    def view_depth(self, view: int) -> np.ndarray | None:
        """(h, w) float32 depth of global view ``view``'s stored crop, or None if none was packed."""
        offsets, data = self._process_state()["columns"][self.view_shard[view]][2:4]
        row = self.view_row[view]
        return decode_depth_crop(data[offsets[row]:offsets[row + 1]])

    # --- samples -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.pairs["pair_id"])

    def set_epoch(self, epoch: int) -> None:
        """Epoch of the training augmentation for plain integer indices (the sampler's keys carry their own)."""
        self.epoch = int(epoch)

    def perturbations(self, index: int, epoch: int | None = None) -> tuple[aug.Perturbation, aug.Perturbation]:
        """(query, reference) perturbations of pair ``index``: drawn from (seed, epoch, index) or stored."""
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch if epoch is None else epoch, index])
            query, ref = (aug.draw_perturbation(rng, self.inplane_p, self.background_p, self.kinds),
                          aug.draw_perturbation(rng, self.inplane_p, self.background_p, self.kinds))
            if self.residual_turn_p > 0:  # drawn last, so p = 0 leaves every other draw as it was
                query = aug.with_residual_turn(rng, query, self.residual_turn_p, self.residual_turn_deg)
            return query, ref
        p = self.pairs
        return tuple(aug.Perturbation(float(p[f"{side}_theta_deg"][index]), int(p[f"{side}_bg"][index]),
                                      int(p[f"{side}_bg_seed"][index])) for side in ("query", "ref"))

    def given_image(self, view: int, theta_deg: float, rgba: np.ndarray | None = None) -> np.ndarray:
        """(h, w, 4) RGBA of global view ``view`` as the model's input is given it: the stored crop
        turned by its perturbation's ``theta_deg`` about the principal point (0: the stored crop)."""
        rgba = decode_view(self.view_bytes(view)) if rgba is None else rgba
        if theta_deg == 0.0:
            return rgba
        centre = np.asarray(self.view_principal[view]) - (self.view_x0[view], self.view_y0[view])
        return turn_image(rgba, theta_deg, tuple(centre))

    def canonical_turns(self, index: int, epoch: int | None = None) -> tuple[float, float]:
        """(query, reference) turn beyond the pair's perturbation that ``canonical=True`` applies:
        :class:`CanonicalTurn` measured on each image as given (:meth:`given_image`)."""
        perturbations = self.perturbations(index, epoch)
        views = (int(self.pairs["query"][index]), int(self.pairs["ref"][index]))
        return tuple(CANONICAL.turn_deg(self.given_image(v, p.theta_deg)) for v, p in zip(views, perturbations))

    def _image(self, view: int, perturbation: aug.Perturbation
               ) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, float, tuple | None]:
        rgba = decode_view(self.view_bytes(view))
        turn, extra = perturbation.theta_deg, 0.0
        if self.canonical:  # the canonical turn of the image as given, on top of its perturbation
            extra = CANONICAL.turn_deg(self.given_image(view, perturbation.theta_deg, rgba))
            turn = perturbation.theta_deg + extra  # one resampling of the stored view by both turns
        turn += perturbation.residual_deg  # after the canonical turn: folded into dR like the others
        background = aug.make_background(perturbation.bg_kind, perturbation.bg_seed, self.image_size,
                                         self._process_state()["backgrounds"])
        outline = self.view_outline[self.view_outline_start[view]:self.view_outline_start[view + 1]]
        offset = (self.view_x0[view], self.view_y0[view])
        image, mask, transform = prepare_view(rgba, self.image_size, int(self.view_size[view]), turn,
                                              background, offset, tuple(self.view_principal[view]), outline,
                                              uint8=True)
        points = None
        if self.points_grid:
            depth = self.view_depth(view)
            if depth is None:
                points = (np.zeros((self.points_grid ** 2, 3), np.float32), np.zeros(self.points_grid ** 2, np.float32))
            else:
                points = patch_surface_points(depth, offset, self.view_K[view], self.view_R[view],
                                              self.view_cam_pos[view], transform, turn, self.image_size,
                                              self.points_grid)
        return image, mask, fold_inplane(self.view_R[view], turn), extra, points

    def __getitem__(self, key) -> dict:
        epoch, index = key if isinstance(key, tuple) else (None, key)
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"pair index {index} out of range for {len(self)} pairs of {self.split_dir}")
        p_query, p_ref = self.perturbations(index, epoch)
        query, query_mask, R_query, query_turn, query_points = self._image(int(self.pairs["query"][index]), p_query)
        ref, ref_mask, R_ref, ref_turn, ref_points = self._image(int(self.pairs["ref"][index]), p_ref)
        sample = {} if query_points is None else {
            "query_points": torch.from_numpy(query_points[0]), "query_points_weight": torch.from_numpy(query_points[1]),
            "ref_points": torch.from_numpy(ref_points[0]), "ref_points_weight": torch.from_numpy(ref_points[1])}
        sample |= {"query": query, "ref": ref, "query_mask": query_mask, "ref_mask": ref_mask,
                   "dR": torch.from_numpy((R_ref @ R_query.T).astype(np.float32))}
        return sample | {
                "query_canonical_deg": query_turn, "ref_canonical_deg": ref_turn,
                "pair_id": int(self.pairs["pair_id"][index]),
                "object_id": self.pairs["object_id"][index], "category": self.pairs["category"][index]}


def augment_options(cfg, model_cfg, points_grid: int) -> dict:
    """PairDataset keyword arguments of a training split from the train and model configs
    (one place, so the train stage and the probes augment alike)."""
    return dict(inplane_p=cfg.augment_inplane_p, background_p=cfg.augment_background_p,
                canonical=model_cfg.canonical_inplane, points_grid=points_grid,
                residual_turn_p=cfg.augment_residual_turn_p, residual_turn_deg=cfg.augment_residual_turn_deg)


PAIR_COLUMNS = ("pair_id", "object_id", "category", "query", "ref", "query_view", "ref_view", "angle_deg",
                "query_theta_deg", "ref_theta_deg", "query_bg", "ref_bg", "query_bg_seed", "ref_bg_seed")


def _read_index(split_dir: Path, manifest: dict) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Per-view arrays (x0, y0, image_size, R, principal, outline, shard, row) and per-pair columns.

    A pair's ``query``/``ref`` become global view indices (shard offset added); ``object_id``
    and ``category`` are lists of str, everything else numpy arrays.
    """
    views: dict[str, list] = {k: [] for k in ("x0", "y0", "image_size", "R", "K", "cam_pos", "principal", "shard",
                                              "row", "outline_start", "outline")}
    pairs: dict[str, list] = {k: [] for k in PAIR_COLUMNS}
    base = 0
    for s, shard in enumerate(manifest["shards"]):
        table = open_table(split_dir, shard["views"], "views")
        for key in ("x0", "y0", "image_size"):
            views[key].append(table.column(key).to_numpy().astype(np.float64 if key != "image_size" else np.int64))
        views["R"].append(np.asarray(table.column("R").combine_chunks().flatten()).reshape(-1, 3, 3))
        K = np.asarray(table.column("K").combine_chunks().flatten()).reshape(-1, 3, 3)
        views["K"].append(K)
        views["principal"].append(K[:, :2, 2])  # (V, 2) cx, cy: centre of the in-plane turn
        views["cam_pos"].append(np.asarray(table.column("cam_pos").combine_chunks().flatten()).reshape(-1, 3))
        outline = table.column("outline").combine_chunks()
        starts = np.asarray(outline.offsets)[:-1]
        views["outline_start"].append((starts - starts[:1]) // 2 + sum(map(len, views["outline"])))
        views["outline"].append(np.asarray(outline.flatten(), dtype=np.float64).reshape(-1, 2))
        views["shard"].append(np.full(table.num_rows, s))
        views["row"].append(np.arange(table.num_rows))
        rows = open_table(split_dir, shard["pairs"], "pairs")
        for key in PAIR_COLUMNS:
            column = rows.column(key)
            pairs[key].append(column.to_pylist() if key in ("object_id", "category") else column.to_numpy())
        pairs["query"][-1] = pairs["query"][-1] + base
        pairs["ref"][-1] = pairs["ref"][-1] + base
        base += table.num_rows
    empty = {"R": np.zeros((0, 3, 3)), "K": np.zeros((0, 3, 3)), "cam_pos": np.zeros((0, 3)),
             "principal": np.zeros((0, 2)), "outline": np.zeros((0, 2))}
    view_arrays = {k: np.concatenate(v) if v else empty.get(k, np.zeros(0, np.int64)) for k, v in views.items()}
    # outline of view i: outline[outline_start[i]:outline_start[i + 1]] (points, not coordinates)
    view_arrays["outline_start"] = np.append(view_arrays["outline_start"], len(view_arrays["outline"]))
    pair_arrays = {k: (list(itertools.chain.from_iterable(v)) if k in ("object_id", "category")
                       else np.concatenate(v) if v else np.zeros(0, np.int64)) for k, v in pairs.items()}
    return view_arrays, pair_arrays


class _LazyImages(Sequence):
    """The user's background images of a split, decoded on first use (a few dozen kept per process)."""

    def __init__(self, offsets: np.ndarray, data: np.ndarray, table):
        self.offsets, self.data, self.table = offsets, data, table
        self._decode = functools.lru_cache(maxsize=64)(self._decode_uncached)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def _decode_uncached(self, i: int) -> np.ndarray:
        return cv2.cvtColor(decode_png(self.data[self.offsets[i]:self.offsets[i + 1]], cv2.IMREAD_COLOR),
                            cv2.COLOR_BGR2RGB)

    def __getitem__(self, i):
        return self._decode(int(i))


class PairSampler(Sampler):
    """This rank's share of one epoch: disjoint across ranks, every pair once per epoch in total.

    The order is a permutation from (seed, epoch) (or 0..n-1 without shuffle); rank k takes
    entries k, k + world_size, ... It yields (epoch, index) keys for :class:`PairDataset`.
    ``rank``/``world_size`` default to the initialised torch.distributed group, else 0 / 1.
    """

    def __init__(self, n: int, shuffle: bool = True, seed: int = 0, rank: int | None = None,
                 world_size: int | None = None):
        if rank is None or world_size is None:
            dist = torch.distributed
            active = dist.is_available() and dist.is_initialized()
            rank = (dist.get_rank() if active else 0) if rank is None else rank
            world_size = (dist.get_world_size() if active else 1) if world_size is None else world_size
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"PairSampler: rank {rank} is not in 0..{world_size - 1}")
        self.n, self.shuffle, self.seed, self.rank, self.world_size = n, shuffle, seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def indices(self) -> np.ndarray:
        order = (np.random.default_rng([self.seed, self.epoch]).permutation(self.n) if self.shuffle
                 else np.arange(self.n))
        return order[self.rank::self.world_size]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.epoch
        return iter([(epoch, int(i)) for i in self.indices()])

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world_size))


def make_loader(split_dir: str | Path, image_size: int, batch_size: int, workers: int = 0, seed: int = 0,
                augment: bool | None = None, shuffle: bool | None = None, rank: int | None = None,
                world_size: int | None = None, verify: bool = True, **dataset_options) -> DataLoader:
    """A DataLoader over one split with a :class:`PairSampler`; call ``loader.sampler.set_epoch(e)`` each epoch.

    ``shuffle`` defaults to training (augmented) data only. Workers persist across epochs;
    the sampler's keys carry the epoch to them.
    """
    dataset = PairDataset(split_dir, image_size, augment=augment, seed=seed, verify=verify, **dataset_options)
    sampler = PairSampler(len(dataset), shuffle=dataset.augment if shuffle is None else shuffle, seed=seed,
                          rank=rank, world_size=world_size)
    # spawn, not fork: a process that has run OpenCV's or Mesa's thread pools (the renderer,
    # SIFT, cv2.warpAffine) can deadlock a forked child on a lock held by one of those threads.
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=workers,
                      persistent_workers=workers > 0, prefetch_factor=4 if workers > 0 else None,
                      multiprocessing_context="spawn" if workers > 0 else None)


# --- a look at what the model sees ---------------------------------------------------------

def preview(dataset: PairDataset, indices: Sequence[int], epoch: int = 0) -> np.ndarray:
    """(H, W, 3) uint8 RGB sheet: one row per pair, query | reference | both masks, with its label."""
    rows = []
    for index in indices:
        sample = dataset[(epoch, int(index))]
        tiles = [np.ascontiguousarray(sample[k].permute(1, 2, 0).numpy()) for k in ("query", "ref")]
        tiles += [np.repeat(sample[k][0].numpy()[..., None] * np.uint8(255), 3, axis=2)
                  for k in ("query_mask", "ref_mask")]
        row = np.concatenate([np.pad(t, ((0, 0), (0, 4), (0, 0)), constant_values=255) for t in tiles], axis=1)
        angle = float(angular_error_deg(torch.eye(3), sample["dR"]))
        label = f"#{sample['pair_id']} {sample['object_id']}  |dR| = {angle:.0f} deg"
        bar = np.full((22, row.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([bar, row], axis=0))
    return np.concatenate(rows, axis=0)


def main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(description="Write a sheet of packed pairs as the model sees them.")
    parser.add_argument("split_dir", type=Path, help="a packed split, e.g. data/shards/test")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0, help="which pairs (and, for train, which augmentation)")
    parser.add_argument("--out", type=Path, default=Path("reports/pack_pairs.png"))
    args = parser.parse_args(argv)
    dataset = PairDataset(args.split_dir, args.image_size, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    indices = np.sort(rng.choice(len(dataset), size=min(args.pairs, len(dataset)), replace=False))
    sheet = preview(dataset, indices)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out}: {len(indices)} pairs of {args.split_dir} ({len(dataset)} in all)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
