"""python -m research turns SPLIT [SPLIT ...]: screen canonical-turn estimators without training.

Each SPLIT is a packed split (``data/shards/val``, ``data/eval_sets/dev_pybullet/test`` ...). For evenly
spaced pairs of it, every estimator turns each view as the model's input is given it (the stored crop
under the pair's fixed perturbation), and the ``canonical`` baseline (identity between the two turned
views, ``pipeline.evaluation.scoring.run_canonical``) is scored against the truth: its mAE and the share
of pairs over 120 deg off. Among estimators of the same frame (the gradient's variants) lower is a better
turn for the model too: where ``canonical`` is over 120 deg off, the network's answer mostly is as well
(docs/probes.md, twenty-ninth stop). A turn into another frame is not: the default's network given the
world-up oracle is 14 to 23 deg worse, having learned its inputs bright side down (thirtieth stop).

Estimators:
    gradient   the default, ``sacpose.preprocess.canonical_turn_deg`` (the mean shading gradient down)
    world_up   an oracle: world +z, read from the view's camera, turned down. The renders have no roll,
               so this undoes the perturbation exactly: the ceiling of any estimator of "up"
    key_light  an oracle: the render's key light (rebuilt from ``--params``' ``render:`` section and the
               object id, as the render stage drew it), its source turned down: the ceiling of
               estimators of the light's direction, which is what the shading gradient reads
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Callable

import numpy as np

from pipeline.pairs.loader import PairDataset
from sacpose.preprocess import canonical_turn_deg, fold_inplane, unfold_turns

COMMAND = "turns"  # python -m research COMMAND
OVER_DEG = 120.0

# estimator(rgba as given, R of the view as given (world -> camera), object id) -> counter-clockwise turn, deg
Estimator = Callable[[np.ndarray, np.ndarray, str], float]


def turn_pointing_down(direction_uv: np.ndarray) -> float:
    """The counter-clockwise on-screen turn that points an image direction (u right, v down) straight down,
    the convention of :func:`sacpose.preprocess.canonical_turn_deg`."""
    theta = np.degrees(np.arctan2(direction_uv[1], direction_uv[0])) - 90.0
    return float((theta + 180.0) % 360.0 - 180.0)


def world_up_turn(rgba: np.ndarray, R: np.ndarray, object_id: str) -> float:
    """Oracle: world +z in the image is R's third column's (x, y); turned to point down."""
    return turn_pointing_down(-R[:2, 2])  # -up down is up pointing up: a constant half turn either way


def key_light_estimator(params_path: Path) -> Estimator:
    """Oracle of the render's key light, rebuilt per object from ``params_path``'s ``render:`` section."""
    from pipeline.params import load_params
    from pipeline.rendering.units import object_setup

    config = load_params(params_path).render
    directions: dict[str, np.ndarray] = {}

    def turn(rgba: np.ndarray, R: np.ndarray, object_id: str) -> float:
        if object_id not in directions:
            directions[object_id] = object_setup(config, object_id)[1].direction  # travels from the light
        towards_light = -(R @ directions[object_id])[:2]
        return turn_pointing_down(towards_light)

    return turn


def rotation_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Geodesic angle between two rotations, deg."""
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1.0) / 2.0, -1.0, 1.0))))


def canonical_errors(split_dir: Path, estimators: dict[str, Estimator], pairs: int = 1500
                     ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(pair indices, per estimator the ``canonical`` baseline's error of each of them, deg)."""
    dataset = PairDataset(split_dir, 64, augment=False, verify=False)
    chosen = np.unique(np.linspace(0, len(dataset) - 1, min(pairs, len(dataset))).round().astype(int))
    errors = {name: np.empty(len(chosen)) for name in estimators}
    for k, index in enumerate(chosen):
        turns, Rs = [], []
        for side, perturbation in zip(("query", "ref"), dataset.perturbations(index)):
            view = int(dataset.pairs[side][index])
            rgba = dataset.given_image(view, perturbation.theta_deg)
            Rs.append((rgba, fold_inplane(dataset.view_R[view], perturbation.theta_deg)))
        truth = Rs[1][1] @ Rs[0][1].T  # (3, 3) query camera -> reference camera
        object_id = dataset.pairs["object_id"][index]
        for name, estimator in estimators.items():
            turn_query, turn_ref = (estimator(rgba, R, object_id) for rgba, R in Rs)
            errors[name][k] = rotation_angle_deg(truth, unfold_turns(np.eye(3), turn_query, turn_ref))
    return chosen, errors


def summary(errors: np.ndarray) -> dict[str, float]:
    return {"mae_deg": round(float(errors.mean()), 2), "share_over_120": round(float((errors > OVER_DEG).mean()), 4)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m research {COMMAND}", description=__doc__.splitlines()[0])
    parser.add_argument("splits", type=Path, nargs="+", help="packed split folders")
    parser.add_argument("--pairs", type=int, default=1500, help="evenly spaced pairs scored per split")
    parser.add_argument("--params", type=Path, default=None,
                        help="params.yaml the views were rendered with: adds the key_light oracle")
    parser.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = parser.parse_args(argv)
    estimators: dict[str, Estimator] = {"gradient": lambda rgba, R, object_id: canonical_turn_deg(rgba),
                                        "world_up": world_up_turn}
    if args.params is not None:
        estimators["key_light"] = key_light_estimator(args.params)
    result = {}
    for split in args.splits:
        if not (split / "manifest.json").is_file():
            print(f"{split}: not a packed split (no manifest.json)", file=sys.stderr)
            return 2
        chosen, errors = canonical_errors(split, estimators, args.pairs)
        result[str(split)] = {"pairs": len(chosen)} | {name: summary(e) for name, e in errors.items()}
        cells = "  ".join(f"{name} {s['mae_deg']:.1f} ({100 * s['share_over_120']:.1f} % > 120)"
                          for name, s in result[str(split)].items() if name != "pairs")
        print(f"{split} ({len(chosen)} pairs): {cells}")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0
