"""A training probe: train params.yaml (plus overrides) for a number of steps and log a learning curve.

    python -m research train --name residual50 --steps 1500 --eval-every 500 -S train.augment_residual_turn_p=0.5

Every ``--eval-every`` steps it scores a fixed subset of the training pairs (no augmentation,
the model in eval mode), the validation pairs (seen categories, other objects) and the test
pairs (unseen categories): mean angular error and Acc@30. Writes ``probes/<name>.json``; the
runs behind ``docs/probes.md`` come from here. Same data, seed and schedule for every probe,
so curves over the same steps compare like for like.
"""
from __future__ import annotations

import argparse

import json
import logging
import time
from pathlib import Path

import torch

from pipeline.pairs.loader import augment_options, make_loader
from pipeline.params import params_with_overrides
from sacpose.metrics import summarise_errors
from sacpose.model import SACPose
from sacpose.training import (
    LossModule,
    compile_step,
    make_optimizer,
    make_schedule,
    optimisation_step,
    rotation_errors,
    seed_everything,
    to_device,
)

COMMAND = "train"  # python -m research COMMAND


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m research {COMMAND}", description=__doc__.splitlines()[0])
    parser.add_argument("--name", required=True)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--eval-every", type=int, default=300)
    parser.add_argument("--train-subset", type=int, default=256, help="training pairs scored per evaluation")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--shards", type=Path, default=Path("data/shards"), help="train/ (and val/, test/) shards")
    parser.add_argument("--test-shards", type=Path, default=None,
                        help="test shards scored instead of --shards/test (the same unseen pairs across probes)")
    parser.add_argument("--save", type=Path, default=None, help="write the final weights (a model file evaluate loads)")
    parser.add_argument("--extra", action="append", default=[],
                        help="NAME=DIR: a further packed split scored at every evaluation (e.g. the development set)")
    parser.add_argument("-S", "--set", action="append", default=[], help="params override key=value")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    params = params_with_overrides(args.set)
    cfg, mcfg = params.train, params.model
    seed_everything(cfg.seed, cfg.deterministic)
    points_grid = mcfg.points_grid if params.loss.geometry_weight > 0 else 0
    train_loader = make_loader(args.shards / "train", mcfg.image_size, cfg.batch_size, seed=cfg.seed,
                               **augment_options(cfg, mcfg, points_grid))
    subset = torch.utils.data.Subset(
        make_loader(args.shards / "train", mcfg.image_size, cfg.batch_size, seed=cfg.seed, augment=False,
                    canonical=mcfg.canonical_inplane).dataset,
        list(range(0, len(train_loader.dataset), max(1, len(train_loader.dataset) // args.train_subset))))
    fixed = {"train": torch.utils.data.DataLoader(subset, batch_size=64),
             "val": make_loader(args.shards / "val", mcfg.image_size, 64, canonical=mcfg.canonical_inplane),
             "test": make_loader(args.test_shards or args.shards / "test", mcfg.image_size, 64, canonical=mcfg.canonical_inplane)}
    for item in args.extra:
        name, _, folder = item.partition("=")
        fixed[name] = make_loader(Path(folder), mcfg.image_size, 64, canonical=mcfg.canonical_inplane)
    torch.manual_seed(cfg.seed)
    model = SACPose(mcfg, params.loss)
    optimizer = make_optimizer(model, cfg)
    # the schedule of a run of exactly --steps steps
    steps_per_epoch = len(train_loader)
    epochs = -(-args.steps // steps_per_epoch)
    from dataclasses import replace
    schedule = make_schedule(optimizer, replace(cfg, epochs=epochs, max_steps=args.steps), steps_per_epoch)
    curve, step, start = [], 0, time.perf_counter()

    def evaluate():
        row = {"step": step, "seconds": round(time.perf_counter() - start, 1)}
        for name, loader in fixed.items():
            s = summarise_errors(rotation_errors(model, loader, torch.device("cpu"), views="given")["error_deg"])
            row[f"{name}_mae"], row[f"{name}_acc30"], row[f"{name}_acc15"] = s["mae_deg"], s["acc30"], s["acc15"]
        curve.append(row)
        logging.info("%s", row)

    evaluate()
    net = LossModule(model)
    compiled = compile_step(net, cfg, args.steps)
    epoch = 0
    while step < args.steps:
        train_loader.sampler.set_epoch(epoch)
        train_loader.dataset.set_epoch(epoch)
        model.train()
        for batch in train_loader:
            losses = optimisation_step(net, to_device(batch, torch.device("cpu")), step, optimizer, schedule, cfg,
                                       compiled)
            step += 1
            if step % 50 == 0:
                logging.info("step %d %s", step, {k: round(float(v), 3) for k, v in losses.items()})
            if step % args.eval_every == 0 or step == args.steps:
                evaluate()
            if step >= args.steps:
                break
        epoch += 1
    if args.save:
        from pipeline.config import to_mapping
        from sacpose.checkpoint import save_model
        save_model(args.save, model, to_mapping(params), probe=args.name)
    out = Path("probes") / f"{args.name}.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"name": args.name, "overrides": args.set, "steps": args.steps, "curve": curve}, indent=1))
    print(json.dumps(curve[-1]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
