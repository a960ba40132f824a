"""Fine-tune a trained model on photos of LINEMOD's 8 training objects (the paper's LINEMOD setting).

    python -m pipeline.stages.finetune --root /data/bop/lm [--init models/sacpose.pt] [--out models/sacpose_lm.pt] \
        [--objects ape,can,eggbox,glue,holepuncher,iron,lamp,phone] [--params params.yaml]

Continues training the weights of ``--init`` on the paper's LINEMOD pairs (``pipeline.evaluation.real``:
in-plane-zeroed angle under ``evaluate.linemod.max_pair_angle_deg``, ``pairs_per_object``
from ``evaluate.linemod.seed``) of the training objects, with the ``train`` section's
optimiser, schedule, epochs and augmentation, and writes a model file that ``predict``,
``evaluate`` (``evaluate.compare_models``) and this command read like any other. The photos
are packed into the shard format in a temporary folder, as for evaluation, with split
``train``, so the loader augments them exactly as it does the renders. With
``evaluate.linemod.background: keep`` the photo's own background stays and no synthetic
background is pasted (``augment_background_p`` is 0 here: pasting needs a black background).
A training object that is also one of ``evaluate.linemod.objects`` is an error: the section
would then score objects the model was tuned on.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import tempfile
from pathlib import Path

from pipeline.formats.bop import LM_TRAIN_OBJECTS, resolve_object_ids
from pipeline.cli import start_stage, timed
from pipeline.pairs.loader import make_loader
from pipeline.params import Params
from pipeline.formats.real_views import RealDataError
from pipeline.evaluation.real import linemod_pairs_by_object, linemod_views, pack_real
from sacpose.checkpoint import load_model, save_model
from sacpose.training import resolve_device, seed_everything, train

log = logging.getLogger("pipeline.stages.finetune")


def finetune(params: Params, root: str, objects: tuple[str, ...], init: Path, out: Path) -> Path:
    """Train ``init``'s weights further on LINEMOD pairs of ``objects`` and write them to ``out``."""
    held_out = set(resolve_object_ids(params.evaluate.linemod.objects))
    shared = sorted(held_out & set(resolve_object_ids(objects)))
    if shared:
        raise RealDataError(f"fine-tuning objects {shared} are also evaluate.linemod.objects: the linemod section "
                            "would score objects the model was tuned on")
    cfg = dataclasses.replace(params.evaluate.linemod, root=root, objects=tuple(objects))
    views, read = linemod_views(cfg)
    pairs = linemod_pairs_by_object(views, cfg)
    device = resolve_device(params.train.device)
    model, meta = load_model(init, device)
    seed_everything(params.train.seed, params.train.deterministic)
    background_p = params.train.augment_background_p if cfg.background == "black" else 0.0
    with tempfile.TemporaryDirectory(prefix="sacpose-finetune-") as tmp:
        # any_turn: the augmentation turns each photo by any angle, so store what any turn's crop reads
        manifest = pack_real("train", views, pairs, Path(tmp) / "train", cfg.background, any_turn=True)
        log.info("fine-tuning %s on %d pairs of %d photos of %s (%s skipped)", init, manifest["counts"]["pairs"],
                 manifest["counts"]["views"], ", ".join(objects), read["skipped"] or "none")
        loader = make_loader(Path(tmp) / "train", model.cfg.image_size, params.train.batch_size,
                             workers=params.train.workers, seed=params.train.seed, rank=0, world_size=1,
                             inplane_p=params.train.augment_inplane_p, background_p=background_p,
                             canonical=model.cfg.canonical_inplane,
                             points_grid=model.cfg.points_grid if model.loss_cfg.geometry_weight > 0 else 0)
        model = train(model, loader, params.train, Path(tmp) / "last.pt", "finetune")
    save_model(out, model, meta.get("params") or {}, finetuned_from=str(init),
               finetune={"root": str(root), "objects": list(objects), "pairs": manifest["counts"]["pairs"],
                         "seed": cfg.seed, "train": dataclasses.asdict(params.train)})
    log.info("wrote %s", out)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml", help="params file (default: ./params.yaml)")
    parser.add_argument("--root", required=True, help="BOP dataset folder (LINEMOD: .../lm)")
    parser.add_argument("--objects", default=",".join(LM_TRAIN_OBJECTS),
                        help="comma-separated LM names or BOP ids (default: the paper's 8 training objects)")
    parser.add_argument("--init", type=Path, default=Path("models/sacpose.pt"), help="model to continue from")
    parser.add_argument("--out", type=Path, default=Path("models/sacpose_lm.pt"))
    args, params = start_stage(parser, argv)
    try:
        with timed(log, "finetune"):
            finetune(params, args.root, tuple(o for o in args.objects.split(",") if o), args.init, args.out)
    except (RealDataError, ValueError) as err:
        log.error("%s", err)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
