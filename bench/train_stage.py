"""Training throughput of the train stage itself on the real shards: params.yaml against variants of its
``train:`` section (``--variant NAME:key=value,...``), alternating over rounds.

    python -m bench.train_stage [--shards data/shards] [--split data/split.json] [--steps 200]
        [--rounds 2] [--variant NAME:key=value,key=value ...] [--out metrics/bench_train_stage.json]

Each run is the stage's command (``python -m pipeline.stages.train``) over params.yaml with ``max_steps``
and the variant's settings; pairs/s is the stage's own (dvclive ``train/pairs_per_s``: the epoch's
pairs over its training time, start-up and per-epoch scoring left out; per-epoch validation is
left out too, the runs see ``train/`` only). Where ``bench/step_variants.py`` times the model's
step on random batches, this times what a run does: the loader on real crops, logging, the
optimiser, the process layout. Without ``--variant`` it measures one DataLoader worker.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def run_stage(shards: Path, split: Path, work: Path, train: dict) -> float:
    """One training run in ``work``; the stage's last logged pairs/s."""
    raw = yaml.safe_load((ROOT / "params.yaml").read_text())
    raw["train"].update(train)
    work.mkdir(parents=True)
    (work / "shards").mkdir()
    (work / "shards" / "train").symlink_to(shards.resolve() / "train")
    (work / "params.yaml").write_text(yaml.safe_dump(raw))
    env = {k: v for k, v in os.environ.items() if k != "WORLD_SIZE"}
    command = [sys.executable, "-m", "pipeline.stages.train", "--params", str(work / "params.yaml"),
               "--shards", str(work / "shards"), "--split", str(split.resolve()), "--model", str(work / "m.pt"),
               "--checkpoint", str(work / "ck" / "last.pt"), "--live", str(work / "live"),
               "--summary", str(work / "train.json")]
    subprocess.run(command, cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL)
    rows = (work / "live" / "plots" / "metrics" / "train" / "pairs_per_s.tsv").read_text().split("\n")[1:]
    return float([r for r in rows if r][-1].split("\t")[1])


BASELINE = "default"
DEFAULT_VARIANTS = ("workers1:workers=1",)


def parse_variant(spec: str) -> tuple[str, dict]:
    """'name:workers=1,batch_size=8' -> ('name', {'workers': 1, 'batch_size': 8}): keys of ``train:``."""
    name, _, settings = spec.partition(":")
    items = [item.partition("=") for item in settings.split(",")] if settings else []
    if not name or not items or not all(key and eq for key, eq, _ in items) or name == BASELINE:
        raise SystemExit(f"--variant {spec!r}: expected NAME:key=value[,key=value] (keys of train:), not named {BASELINE!r}")
    return name, {key.removeprefix("train."): yaml.safe_load(value) for key, _, value in items}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=Path, default=ROOT / "data" / "shards")
    ap.add_argument("--split", type=Path, default=ROOT / "data" / "split.json")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variant", action="append", default=None, help="NAME:key=value[,key=value] (repeatable)")
    ap.add_argument("--out", type=Path, default=ROOT / "metrics" / "bench_train_stage.json")
    args = ap.parse_args()
    variants = {BASELINE: {}, **dict(parse_variant(s) for s in (args.variant or DEFAULT_VARIANTS))}
    if not (args.shards / "train" / "manifest.json").is_file():  # a fresh clone: `make bench` goes on
        reason = f"{args.shards / 'train'}: no packed shards (run `dvc repro pack` first)"
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"skipped": reason}, indent=1) + "\n")
        print(f"bench/train_stage.py skipped: {reason}")
        return
    # epochs: enough that max_steps ends the run even on a small split; log at least once
    common = {"epochs": 1000, "max_steps": args.steps, "log_every_steps": min(10, args.steps)}
    pairs_per_s: dict[str, list[float]] = {name: [] for name in variants}
    with tempfile.TemporaryDirectory(prefix="bench-train-stage-") as tmp:
        for r in range(args.rounds):
            for name, train in variants.items():
                work = Path(tmp) / f"{name}-{r}"
                pairs_per_s[name].append(run_stage(args.shards, args.split, work, {**common, **train}))
                print(f"round {r + 1}/{args.rounds} {name}: {pairs_per_s[name][-1]:.1f} pairs/s, "
                      f"load {os.getloadavg()[0]:.2f}", flush=True)
    median = {n: statistics.median(v) for n, v in pairs_per_s.items()}
    result = {"baseline": BASELINE, "steps": args.steps, "rounds": args.rounds, "variants": variants,
              "pairs_per_s": pairs_per_s, "pairs_per_s_median": median,
              "step_time_ratio_to_default": {n: median[BASELINE] / median[n] for n in median},
              "load_avg_1min_at_end": os.getloadavg()[0]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    for n in median:
        print(f"{n:12s} {median[n]:6.1f} pairs/s  step {result['step_time_ratio_to_default'][n]:.3f}x the default's")


if __name__ == "__main__":
    main()
