"""Where a training step's time goes: the loader, forward, backward and optimiser of params.yaml's model
on real batches, and the operators that cost most (torch.profiler, self CPU time).

    python -m research profile data/shards/train [--steps 30] [--threads 2] [-S model.match_grid=16]

Prints median milliseconds per phase over ``--steps`` steps after ``--warmup`` and the top operators;
``--out`` writes them as JSON.
"""
from __future__ import annotations

import argparse

import json
import statistics
import time
from pathlib import Path

import torch

from pipeline.pairs.loader import augment_options, make_loader
from pipeline.params import params_with_overrides
from sacpose.model import SACPose
from sacpose.training import LossModule, make_optimizer, seed_everything

COMMAND = "profile"  # python -m research COMMAND


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m research {COMMAND}", description=__doc__.splitlines()[0])
    parser.add_argument("train_dir", type=Path)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("-S", "--set", action="append", default=[], help="params override key=value")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    params = params_with_overrides(args.set)
    cfg, mcfg = params.train, params.model
    seed_everything(cfg.seed, cfg.deterministic)
    points_grid = mcfg.points_grid if params.loss.geometry_weight > 0 else 0
    loader = make_loader(args.train_dir, mcfg.image_size, cfg.batch_size, seed=cfg.seed,
                         **augment_options(cfg, mcfg, points_grid))
    model = SACPose(mcfg, params.loss).train()
    net = LossModule(model)
    optimizer = make_optimizer(model, cfg)
    phases = {"loader": [], "forward": [], "backward": [], "optimiser": []}
    batches = iter(loader)

    def step(record: bool):
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        losses = net(batch)
        t2 = time.perf_counter()
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip or 1e9)
        optimizer.step()
        t4 = time.perf_counter()
        if record:
            for name, (a, b) in zip(phases, [(t0, t1), (t1, t2), (t2, t3), (t3, t4)]):
                phases[name].append(1000 * (b - a))

    for _ in range(args.warmup):
        step(False)
    for _ in range(args.steps):
        step(True)
    medians = {name: round(statistics.median(v), 1) for name, v in phases.items()}
    medians["step"] = round(sum(medians.values()), 1)
    print("median ms:", medians)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            step(False)
    table = prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top)
    print(table)
    if args.out:
        args.out.write_text(json.dumps({"overrides": args.set, "threads": args.threads, "median_ms": medians}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
