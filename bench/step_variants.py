"""Training-step cost of params.yaml variants against params.yaml itself, in one run.

Each variant is params.yaml with ``key=value`` overrides (a probe's -S settings): its model is built
from the same seed, trains on the same batches (random pairs in the loader's contract, with surface
points) and the variants alternate over rounds in one process, so load from other processes hits
them alike. The ratio to the default is what a probe's extra or saved training time is judged by.

    python -m bench.step_variants [--out metrics/bench_step_variants.json] [--threads 2] [--rounds 6]
        [--variant NAME:key=value,key=value ...]

Without ``--variant`` it measures the previous defaults against the current default (docs/probes.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch
import yaml

from bench.model import PARAMS, make_batch
from pipeline.params import load_params, parse_params
from sacpose import SACPose
from sacpose.training import LossModule, make_optimizer, seed_everything
from pipeline.params import apply_overrides

BASELINE = "default"
DEFAULT_VARIANTS = (  # against the fourteenth stop's default (0 interaction, 1 correspondence, 2 fine blocks)
    "thirteenth:model.interaction_depth=1,model.fine_depth=1",
    "tenth:model.interaction_depth=2,model.correspondence_depth=3,model.fine_depth=0",
    "mlp2:model.mlp_ratio=2",
)


def parse_variant(spec: str) -> tuple[str, list[str]]:
    """'name:a.b=1,c.d=x' -> ('name', ['a.b=1', 'c.d=x'])."""
    name, _, settings = spec.partition(":")
    items = settings.split(",") if settings else []
    if not name or not items or not all("=" in item for item in items):
        raise SystemExit(f"--variant {spec!r}: expected NAME:key=value[,key=value]")
    return name, items


def variant_params(raw: dict, overrides: list[str]):
    """params.yaml's mapping with a probe's key=value overrides, validated by pipeline.params like any params file."""
    return parse_params(apply_overrides(raw, overrides), "params.yaml with -S")


class Variant:
    def __init__(self, name: str, params, batches: list[dict]):
        self.name, self.batches, self.step_s = name, batches, []
        seed_everything(0, params.train.deterministic)
        model = SACPose(params.model, params.loss).train()
        self.parameters = sum(p.numel() for p in model.parameters())
        self.net, self.optimizer = LossModule(model), make_optimizer(model, params.train)

    def step(self, batch: dict) -> float:
        losses = self.net(batch)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.optimizer.step()
        return float(losses["loss"].detach())

    def time_round(self) -> None:
        start = time.perf_counter()
        for batch in self.batches:
            self.step(batch)
        self.step_s.append((time.perf_counter() - start) / len(self.batches))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="metrics/bench_step_variants.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--steps", type=int, default=8, help="training steps per variant per round")
    ap.add_argument("--variant", action="append", default=None, help="NAME:key=value[,key=value] (repeatable)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    raw = yaml.safe_load(PARAMS.read_text())
    specs = dict(parse_variant(s) for s in (args.variant or DEFAULT_VARIANTS))
    if BASELINE in specs:
        raise SystemExit(f"--variant name {BASELINE!r} is the baseline's")
    base = load_params(PARAMS)
    batches = [make_batch(base.train.batch_size, base.model.image_size, base.model.points_grid)
               for _ in range(args.steps)]
    variants = {BASELINE: Variant(BASELINE, base, batches)}
    for name, overrides in specs.items():
        params = variant_params(raw, overrides)
        if params.model.image_size != base.model.image_size:
            raise SystemExit(f"variant {name}: changes model.image_size; this bench feeds every variant the same images")
        own = batches if params.model.points_grid == base.model.points_grid else [  # the same images and
            make_batch(base.train.batch_size, base.model.image_size, params.model.points_grid)  # rotations, the
            for _ in range(args.steps)]  # surface points on the variant's own grid (model.match_grid)
        variants[name] = Variant(name, params, own)
    for v in variants.values():  # warm-up
        v.step(v.batches[0])
    for r in range(args.rounds):
        for v in variants.values():
            v.time_round()
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    median = {n: statistics.median(v.step_s) for n, v in variants.items()}
    result = {"baseline": BASELINE, "threads": args.threads, "rounds": args.rounds, "steps_per_round": args.steps,
              "batch_size": base.train.batch_size, "load_avg_1min_at_end": os.getloadavg()[0],
              "overrides": {n: specs.get(n, []) for n in variants},
              "parameters": {n: v.parameters for n, v in variants.items()},
              "train_step_s_median": median,
              "ratio_to_default": {n: median[n] / median[BASELINE] for n in variants}}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    for n in variants:
        print(f"{n:10s} {median[n] * 1e3:7.1f} ms  {result['ratio_to_default'][n]:.3f}x  "
              f"{variants[n].parameters / 1e6:.2f}M parameters")


if __name__ == "__main__":
    main()
