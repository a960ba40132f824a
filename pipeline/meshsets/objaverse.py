"""Objaverse-LVIS subsets: annotation file + local ``.glb`` folder -> the CSV manifest of ``meshes.source``.

    python -m pipeline.meshsets.objaverse --lvis lvis-annotations.json --glbs ~/.objaverse/hf-objaverse-v1/glbs
                                 --out data/objaverse.csv [--categories mug chair ...]
                                 [--objects-per-category N] [--seed S] [--params params.yaml]

``lvis-annotations.json`` maps each LVIS category to the uids of its objects. The chosen
categories (default: every category with an object on disk) give up to
``--objects-per-category`` objects each, drawn with a generator of (seed, category), so
adding a category never changes the objects of another. The defaults of the three choices
are ``meshes.categories``, ``meshes.objects_per_category`` and ``meshes.seed`` of the
params file. A uid whose ``.glb`` is not on disk is counted, not fatal; nothing is
downloaded. The same selection picks the objects of a Zero123 ``views_release`` root
(``pipeline.formats.views_release``).
"""
from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import os
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from pipeline.files import write_atomic
from pipeline.seeds import stable_int

log = logging.getLogger("pipeline.meshsets.objaverse")


class LvisError(ValueError):
    """An annotation file or a category request that cannot be used at all."""


def load_lvis(path: str | Path) -> dict[str, list[str]]:
    """The annotation file as {category: sorted uids}; a malformed file is an error naming it."""
    path = Path(path)
    if not path.is_file():
        raise LvisError(f"{path}: LVIS annotation file not found")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise LvisError(f"{path}: not a readable JSON file: {err}") from None
    if not isinstance(data, dict):
        raise LvisError(f"{path}: expected a JSON object category -> list of uids, got {type(data).__name__}")
    out = {}
    for category, uids in data.items():
        if not isinstance(uids, list) or not all(isinstance(u, str) and u for u in uids):
            raise LvisError(f"{path}: category {category!r} must map to a list of uid strings")
        out[str(category)] = sorted(set(uids))
    return out


@dataclass
class Selection:
    """The chosen (uid, category) pairs and what was left out, for the log."""

    objects: list[tuple[str, str]] = field(default_factory=list)  # sorted by (category, uid)
    not_on_disk: int = 0  # annotated uids of the chosen categories without local data
    not_annotated: int = 0  # local uids that no LVIS category lists
    multi_category: int = 0  # uids listed under several categories (kept in the first)
    empty_categories: list[str] = field(default_factory=list)  # chosen categories with nothing on disk

    def log_summary(self, what: str) -> None:
        categories = len({c for _, c in self.objects})
        log.info("%s: %d objects in %d categories chosen", what, len(self.objects), categories)
        if self.not_annotated:
            log.info("%s: %d local uids are not in the LVIS annotations and are skipped", what, self.not_annotated)
        if self.not_on_disk:
            log.info("%s: %d annotated uids of the chosen categories are not on disk", what, self.not_on_disk)
        if self.multi_category:
            log.info("%s: %d uids are listed under several categories; each kept in the first "
                     "(alphabetical)", what, self.multi_category)
        if self.empty_categories:
            log.warning("%s: %d chosen categories have no object on disk: %s", what, len(self.empty_categories),
                        ", ".join(self.empty_categories[:10]) + (" ..." if len(self.empty_categories) > 10 else ""))


def owners(annotations: Mapping[str, Sequence[str]]) -> tuple[dict[str, str], int]:
    """uid -> its category (the alphabetically first one if listed twice), and how many were."""
    owner: dict[str, str] = {}
    repeated = set()
    for category in sorted(annotations):
        for uid in annotations[category]:
            if uid in owner:
                repeated.add(uid)
            else:
                owner[uid] = category
    return owner, len(repeated)


def select_lvis(annotations: Mapping[str, Sequence[str]], available: Iterable[str], categories: Sequence[str],
                per_category: int, seed: int) -> Selection:
    """Up to ``per_category`` uids of each chosen category that are in ``available``.

    ``categories`` empty means every annotated category that has a uid in ``available``.
    Each category draws from its own generator ``(seed, stable_int("lvis/" + category))``.
    """
    available = set(available)
    unknown = sorted(set(categories) - set(annotations))
    if unknown:
        close = sorted(annotations)[:10]
        raise LvisError(f"categories {', '.join(unknown)} are not in the LVIS annotations "
                        f"({len(annotations)} categories, e.g. {', '.join(close)})")
    owner, repeated = owners(annotations)
    selection = Selection(not_annotated=len(available - set(owner)), multi_category=repeated)
    members: dict[str, list[str]] = {c: [] for c in annotations}
    for uid, category in owner.items():
        members[category].append(uid)
    chosen = sorted(set(categories)) if categories else sorted(c for c in members if available & set(members[c]))
    for category in chosen:
        on_disk = sorted(u for u in members[category] if u in available)
        selection.not_on_disk += len(members[category]) - len(on_disk)
        if not on_disk:
            selection.empty_categories.append(category)
            continue
        rng = np.random.default_rng([seed, stable_int(f"lvis/{category}")])
        picked = rng.choice(len(on_disk), size=min(per_category, len(on_disk)), replace=False)
        selection.objects += [(on_disk[i], category) for i in sorted(picked)]
    return selection


# --- the .glb manifest ---------------------------------------------------------------------

def find_glbs(root: str | Path) -> dict[str, Path]:
    """uid -> path of every ``<uid>.glb`` under ``root`` (Objaverse nests them as ``glbs/000-023/<uid>.glb``)."""
    root = Path(root)
    if not root.is_dir():
        raise LvisError(f"{root}: folder of .glb files not found")
    found: dict[str, Path] = {}
    duplicates = 0
    for path in sorted(root.rglob("*.glb")):
        if path.stem in found:
            duplicates += 1
            continue
        found[path.stem] = path
    if duplicates:
        log.info("%s: %d .glb files repeat a uid found earlier (sorted path order) and are ignored", root, duplicates)
    return found


def manifest_csv(objects: Sequence[tuple[str, str]], paths: Mapping[str, Path], csv_path: Path) -> str:
    """The CSV text ``object_id,category,path``; paths relative to the CSV when below its folder."""
    base = csv_path.resolve().parent
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["object_id", "category", "path"])
    for uid, category in objects:
        path = paths[uid].resolve()
        relative = os.path.relpath(path, base)
        writer.writerow([uid, category, path.as_posix() if relative.startswith("..") else Path(relative).as_posix()])
    return out.getvalue()


def build_manifest(lvis: Path, glbs: Path, out: Path, categories: Sequence[str], per_category: int,
                   seed: int) -> Selection:
    """Select the objects and write the manifest atomically; returns the selection."""
    paths = find_glbs(glbs)
    selection = select_lvis(load_lvis(lvis), paths, categories, per_category, seed)
    if not selection.objects:
        raise LvisError(f"{glbs}: none of the chosen categories has a .glb on disk ({len(paths)} .glb files found)")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, manifest_csv(selection.objects, paths, out))
    return selection


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lvis", type=Path, required=True, help="lvis-annotations.json (category -> uids)")
    parser.add_argument("--glbs", type=Path, required=True, help="folder holding <uid>.glb files (searched recursively)")
    parser.add_argument("--out", type=Path, required=True, help="CSV manifest to write (for meshes.source)")
    parser.add_argument("--categories", nargs="*", default=None, help="LVIS categories (default: meshes.categories, "
                        "empty = all with a .glb on disk)")
    parser.add_argument("--objects-per-category", type=int, default=None, help="default: meshes.objects_per_category")
    parser.add_argument("--seed", type=int, default=None, help="default: meshes.seed")
    parser.add_argument("--params", default="params.yaml", help="params file for the defaults (default ./params.yaml)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    from pipeline.params import MeshesConfig, ParamsError, load_params

    try:
        meshes = load_params(args.params).meshes if Path(args.params).is_file() else MeshesConfig()
    except ParamsError as err:
        log.error("%s", err)
        return 2
    categories = meshes.categories if args.categories is None else tuple(args.categories)
    per_category = meshes.objects_per_category if args.objects_per_category is None else args.objects_per_category
    seed = meshes.seed if args.seed is None else args.seed
    if per_category < 1 or seed < 0:
        parser.error("--objects-per-category must be >= 1 and --seed >= 0")
    try:
        selection = build_manifest(args.lvis, args.glbs, args.out, categories, per_category, seed)
    except LvisError as err:
        log.error("%s", err)
        return 2
    selection.log_summary("objaverse")
    counts = Counter(c for _, c in selection.objects)
    log.info("wrote %s: %d objects (%s)", args.out, len(selection.objects),
             ", ".join(f"{c} {n}" for c, n in sorted(counts.items())[:12]) + (" ..." if len(counts) > 12 else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
