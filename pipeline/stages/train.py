"""Stage ``train``: SAC-Pose from the packed shards.

    python -m pipeline.stages.train [--params params.yaml] --shards data/shards --split data/split.json \
        --model models/sacpose.pt --checkpoint models/checkpoints/last.pt --live dvclive \
        --summary metrics/train.json
    torchrun --nproc_per_node=N -m pipeline.stages.train ...     # DistributedDataParallel

(dvc.yaml's command names every path.) Reads ``SHARDS/train`` (and ``val`` for per-epoch
validation), writes ``MODEL`` (weights, resolved params, split digest: the same code, params
and data give the same bytes), ``MODEL``'s ``.provenance.json`` sidecar (the git commit; not
hashed by DVC) and keeps ``CHECKPOINT``: a rerun after an interruption resumes from it. Logs
every loss term, the learning rate and pairs/s with dvclive under ``LIVE``, and the last loss and
epoch's mAE to ``SUMMARY`` (the DVC metrics of training).
"""
from __future__ import annotations

import json
import logging
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from pipeline.cli import path_field, run_stage
from pipeline.config import to_mapping
from pipeline.files import write_atomic
from pipeline.pairs.loader import augment_options, make_loader
from pipeline.params import Params, section_digest
from sacpose.checkpoint import save_model
from sacpose.confidence import Calibration, auroc, fit_calibration
from sacpose.model import SACPose
from sacpose.training import distributed_context, load_checkpoint, rotation_errors, seed_everything, train

log = logging.getLogger("pipeline.stages.train")
SECTIONS = ("model", "loss", "train")  # the params sections this stage reads (dvc.yaml: its params)


@dataclass(frozen=True)
class TrainPaths:
    """What the train stage reads and writes (dvc.yaml's command passes each)."""

    shards: Path = path_field("packed splits: train/ (and val/)")
    split: Path = path_field("split document: its digest goes into the model file")
    model: Path = path_field("the model file to write (a DVC output)")
    checkpoint: Path = path_field("resumable checkpoint (deliberately no DVC output)")
    live: Path = path_field("dvclive folder")
    summary: Path = path_field("train.json to write: a few training numbers (the DVC metrics)")

    @property
    def provenance(self) -> Path:
        """The model's provenance sidecar (git commit): beside the model, not hashed by DVC."""
        return self.model.with_name(self.model.stem + ".provenance.json")


def training_summary(live_summary: dict) -> dict:
    """What ``dvc metrics show`` prints of training (``fit.*``): the last logged loss and the last
    epoch's mAE on its training and validation subsets (dvclive's metrics.json keeps every key)."""
    fit = {"loss": live_summary.get("train", {}).get("loss")}
    for split, key in (("train_eval", "train_mae"), ("val", "val_mae")):
        if "mae_deg" in live_summary.get(split, {}):
            fit[key] = live_summary[split]["mae_deg"]
    return {"fit": {key: round(value, 3) if isinstance(value, float) else value for key, value in fit.items()}}


def code_version() -> str:
    """The git commit of the code (with '+dirty' for local changes), or 'unknown' outside git."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "sacpose", "pipeline"], capture_output=True,
                               text=True, timeout=10).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def data_digest(split_dir: Path) -> str:
    """The manifest's own digest of a packed split: it changes whenever the shards do."""
    manifest = json.loads((split_dir / "manifest.json").read_text())
    return manifest.get("digest") or section_digest(manifest)


def split_digest(path: Path) -> str:
    """The digest split.json records of itself (what the train/val/test objects were)."""
    return json.loads(path.read_text()).get("digest", "") if path.is_file() else ""


def fingerprint(params: Params, shards: Path) -> str:
    """What a checkpoint must match to be resumed: model, loss, train params and the data."""
    parts = [section_digest(params.model), section_digest(params.loss), section_digest(params.train),
             data_digest(shards / "train")]
    return "-".join(p[:12] for p in parts)


TRAIN_EVAL_PAIRS = 256  # training pairs scored after every epoch, beside validation


def evenly_spaced(count: int, pairs: int) -> list[int]:
    """``pairs`` indices spread evenly over ``range(count)`` (all of them when pairs is 0 or >= count)."""
    if pairs <= 0 or pairs >= count:
        return list(range(count))
    return [i * count // pairs for i in range(pairs)]


def make_scoring_loader(split_dir: Path, params: Params, pairs: int):
    """A fixed, evenly spaced subset of a split's pairs, without augmentation, for the per-epoch curves."""
    full = make_loader(split_dir, params.model.image_size, params.train.batch_size, augment=False,
                       canonical=params.model.canonical_inplane, rank=0, world_size=1).dataset
    return torch.utils.data.DataLoader(torch.utils.data.Subset(full, evenly_spaced(len(full), pairs)),
                                       batch_size=params.train.batch_size)


def build_model(params: Params) -> SACPose:
    torch.manual_seed(params.train.seed)  # the initial weights come from the train seed
    return SACPose(params.model, params.loss)


def calibrate_confidence(model: SACPose, val_loader) -> Calibration | None:
    """P(error < 30 deg) from the evidence of the model's answers (sacpose/confidence.py), fitted on the
    validation subset."""
    if val_loader is None or model.cfg.test_time_views == "given":
        return None
    scored = rotation_errors(model, val_loader, next(model.parameters()).device)
    calibration = fit_calibration(scored, scored["error_deg"])
    terms = " ".join(f"{w:+.3f} {name}" for w, name in zip(calibration.weights[1:], calibration.features))
    log.info("confidence: P(error < 30) = sigmoid(%.3f %s) on %d validation pairs (AUROC %.3f)",
             calibration.weights[0], terms, calibration.pairs,
             auroc(calibration.probability(scored), scored["error_deg"] < 30) or float("nan"))
    return calibration


def run(params: Params, paths: TrainPaths) -> SACPose:
    cfg = params.train
    rank, world = distributed_context()
    seed_everything(cfg.seed, cfg.deterministic)
    train_loader = make_loader(paths.shards / "train", params.model.image_size, cfg.batch_size, workers=cfg.workers,
                               seed=cfg.seed, rank=rank, world_size=world,
                               **augment_options(cfg, params.model, params.model.points_grid if params.loss.geometry_weight > 0 else 0))
    # validation's curve on a fixed subset (train.val_pairs_per_epoch): 20 s an epoch for all 4248 pairs on 2 cores
    val_loader = make_scoring_loader(paths.shards / "val", params, cfg.val_pairs_per_epoch) \
        if (paths.shards / "val" / "manifest.json").is_file() else None
    train_eval_loader = make_scoring_loader(paths.shards / "train", params, TRAIN_EVAL_PAIRS)
    model = build_model(params)
    log.info("model: %.2fM parameters, %d train pairs, %d steps per epoch on %d process(es)",
             sum(p.numel() for p in model.parameters()) / 1e6, len(train_loader.dataset), len(train_loader), world)
    live = None
    if rank == 0:
        from dvclive import Live
        resuming = load_checkpoint(paths.checkpoint, fingerprint(params, paths.shards)) is not None
        live = Live(dir=str(paths.live), resume=resuming, save_dvc_exp=False, dvcyaml=None)
        live.log_params({"train": to_mapping(cfg), "model": to_mapping(params.model)})
    model = train(model, train_loader, cfg, paths.checkpoint, fingerprint(params, paths.shards), val_loader=val_loader, live=live,
                  train_eval_loader=train_eval_loader)
    if rank == 0:
        # The commit goes beside the model, not into it: the same code and data must give the same
        # bytes whatever commit they were run from (a README edit must not change dvc.lock).
        digest = split_digest(paths.split)
        model.calibration = calibrate_confidence(model, val_loader)
        save_model(paths.model, model, to_mapping(params), split_digest=digest)
        write_atomic(paths.provenance, json.dumps({"code_version": code_version(), "split_digest": digest},
                                                  indent=1).encode())
        live.end()
        paths.summary.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(paths.summary, json.dumps(training_summary(live.summary), indent=1).encode())
        log.info("wrote %s", paths.model)
    return model


def main(argv=None) -> int:
    return run_stage(__doc__.splitlines()[0], TrainPaths, SECTIONS, run, log, argv)


if __name__ == "__main__":
    sys.exit(main())
