"""Unseen-category splits: which categories are never trained on, which objects validate.

The benchmark question is "does the model generalise to categories it has never seen?",
so the test split holds whole *categories*; the objects of the remaining (seen)
categories are divided into train and a seen-category validation set
(``split.val_fraction`` of each seen category's objects). ``split.train_objects_per_category``
caps the training objects of each seen category, so the training mix (few objects of each
category, many assemblies) is set apart from the unseen categories' size; the objects it leaves
out are in no split (``left_out_objects`` counts them).

``data/split.json`` lists, per split, the categories and the sorted object ids with their
category, plus the ``split`` params that made it and a sha256 digest of the assignment.
Leakage is impossible by construction and :func:`check_split` verifies it anyway (no test
category and no val or test object in train); a violation raises :class:`LeakageError`.
"""
from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from pipeline.config import to_mapping
from pipeline.files import write_atomic
from pipeline.params import SplitConfig
from pipeline.seeds import stable_int

SPLIT_NAMES = ("train", "val", "test")
SPLIT_SCHEMA_VERSION = 1


class SplitError(ValueError):
    """A split request the mesh set cannot satisfy (unknown category, too few categories)."""


class LeakageError(SplitError):
    """A split in which test categories or held-out objects reach the training set."""


def _objects_by_category(rows: Iterable[Mapping[str, Any]]) -> dict[str, list[str]]:
    by_category: dict[str, list[str]] = defaultdict(list)
    seen: set[str] = set()
    for row in rows:
        if row.get("status", "ok") != "ok":
            continue
        if row["object_id"] in seen:
            raise SplitError(f"mesh index: object_id {row['object_id']!r} appears twice")
        seen.add(row["object_id"])
        by_category[row["category"]].append(row["object_id"])
    return {c: sorted(ids) for c, ids in sorted(by_category.items())}


def choose_test_categories(categories: list[str], config: SplitConfig) -> list[str]:
    """The held-out categories: the explicit list, or ``test_category_count`` drawn with the seed.

    ``train_only_categories`` are never held out; the draw is over the others, so adding a
    train-only family to a mesh set does not change which categories are unseen.
    """
    clash = sorted(set(config.test_categories) & set(config.train_only_categories))
    if clash:
        raise SplitError(f"split.test_categories: {', '.join(clash)} also in split.train_only_categories")
    all_categories = categories
    categories = [c for c in categories if c not in set(config.train_only_categories)]
    if config.test_categories:
        unknown = sorted(set(config.test_categories) - set(categories))
        if unknown:
            raise SplitError(f"split.test_categories: {', '.join(unknown)} not in the mesh set; "
                             f"available categories: {', '.join(categories)}")
        chosen = sorted(set(config.test_categories))
    else:
        if config.test_category_count >= len(categories):
            raise SplitError(f"split.test_category_count={config.test_category_count} leaves no training "
                             f"category: the mesh set has {len(categories)} ({', '.join(categories)})")
        rng = np.random.default_rng([config.seed, stable_int("split/test-categories")])
        chosen = sorted(rng.choice(categories, size=config.test_category_count, replace=False).tolist())
    if len(chosen) >= len(all_categories):
        raise SplitError(f"split.test_categories: holding out all {len(all_categories)} categories leaves "
                         f"nothing to train on; available categories: {', '.join(all_categories)}")
    return chosen


def make_split(rows: Iterable[Mapping[str, Any]], config: SplitConfig) -> dict[str, Any]:
    """The split document for the ``ok`` rows of a mesh index (see module docstring).

    Validation objects are drawn per seen category with a generator derived from
    (seed, category), so adding a category never reshuffles the others. Each seen
    category keeps at least one training object.
    """
    by_category = _objects_by_category(rows)
    categories = sorted(by_category)
    if len(categories) < 2:
        raise SplitError(f"mesh index: {len(categories)} usable categories ({', '.join(categories) or 'none'}); "
                         f"an unseen-category split needs at least 2")
    test_categories = choose_test_categories(categories, config)
    objects: dict[str, dict[str, str]] = {name: {} for name in SPLIT_NAMES}
    for category in categories:
        ids = by_category[category]
        if category in test_categories:
            objects["test"].update({i: category for i in ids})
            continue
        n_val = min(int(np.floor(config.val_fraction * len(ids) + 0.5)), len(ids) - 1)
        rng = np.random.default_rng([config.seed, stable_int(f"split/val/{category}")])
        val = set(rng.choice(ids, size=n_val, replace=False).tolist()) if n_val > 0 else set()
        objects["val"].update({i: category for i in val})
        train = [i for i in ids if i not in val]
        if config.train_objects_per_category and category not in config.train_only_categories:
            train = _capped(train, config.train_objects_per_category, config.seed, category)
        objects["train"].update({i: category for i in train})
    splits = {name: {"categories": sorted(set(objects[name].values())),
                     "objects": dict(sorted(objects[name].items()))} for name in SPLIT_NAMES}
    used = sum(len(s["objects"]) for s in splits.values())
    document = {
        "schema_version": SPLIT_SCHEMA_VERSION,
        "params": to_mapping(config),
        "counts": {name: {"categories": len(s["categories"]), "objects": len(s["objects"])}
                   for name, s in splits.items()},
        "left_out_objects": sum(len(ids) for ids in by_category.values()) - used,
        "splits": splits,
    }
    document["digest"] = split_digest(splits)
    check_split(document)
    return document


def _capped(ids: list[str], limit: int, seed: int, category: str) -> list[str]:
    """``limit`` of ``ids`` (sorted) drawn with a generator of (seed, category); all when there are fewer."""
    if len(ids) <= limit:
        return ids
    rng = np.random.default_rng([seed, stable_int(f"split/train-cap/{category}")])
    return sorted(rng.choice(ids, size=limit, replace=False).tolist())


def split_digest(splits: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of the assignment (what pack and train record)."""
    text = json.dumps(splits, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def check_split(document: Mapping[str, Any]) -> None:
    """Raise :class:`LeakageError` unless train shares no object and no test category with val/test.

    Also checks the structure and the digest, so a hand-edited ``split.json`` cannot
    silently reach pack.
    """
    splits = document.get("splits")
    if not isinstance(splits, Mapping) or set(splits) != set(SPLIT_NAMES):
        raise SplitError(f"split document: 'splits' must hold exactly {', '.join(SPLIT_NAMES)}")
    if document.get("digest") != split_digest(splits):
        raise SplitError("split document: digest does not match its splits (edited by hand? rerun split)")
    owner: dict[str, str] = {}
    for name in SPLIT_NAMES:
        for object_id in splits[name]["objects"]:
            if object_id in owner:
                raise LeakageError(f"split leakage: object {object_id!r} is in both {owner[object_id]} and {name}")
            owner[object_id] = name
    of_objects = {name: set(splits[name]["objects"].values()) for name in SPLIT_NAMES}
    unseen = set(splits["test"]["categories"]) | of_objects["test"]
    leaked = sorted(unseen & (of_objects["train"] | of_objects["val"] | set(splits["train"]["categories"])
                              | set(splits["val"]["categories"])))
    if leaked:
        raise LeakageError(f"split leakage: test (unseen) categories {', '.join(leaked)} also appear in train/val")
    for name in SPLIT_NAMES:
        if sorted(of_objects[name]) != sorted(splits[name]["categories"]):
            raise SplitError(f"split document: {name} categories {splits[name]['categories']} do not match "
                             f"its objects' categories {sorted(of_objects[name])}")
    unseen_val = sorted(of_objects["val"] - of_objects["train"])
    if unseen_val:
        raise SplitError(f"split document: val categories {', '.join(unseen_val)} are not training categories")


def write_split(document: Mapping[str, Any], path: Path) -> None:
    """Write ``split.json`` atomically with sorted keys (byte-identical for the same split)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(document, indent=1, sort_keys=True) + "\n")


def read_split(path: Path) -> dict[str, Any]:
    """Load and check a split document; a missing, malformed or leaking file is an error."""
    if not path.is_file():
        raise SplitError(f"{path}: split file not found (run `python -m pipeline.stages.split` first)")
    try:
        document = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SplitError(f"{path}: not valid JSON: {err}") from None
    try:
        check_split(document)
    except SplitError as err:
        raise type(err)(f"{path}: {err}") from None
    return document
