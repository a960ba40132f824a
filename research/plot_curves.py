"""Learning curves of training probes side by side: train-subset, validation and test mAE against step.

    python -m research plot docs/probes/base.json docs/probes/matchW.json --out docs/probes_curves.png
                                  [--x pairs]

``--x pairs``: against training pairs seen (step x the probe's ``train.batch_size``, params.yaml's
when the probe does not override it), for probes of different batch sizes.

Each JSON is what ``python -m research train`` writes (``curve``: rows with step, train_mae, val_mae, test_mae).
"""
from __future__ import annotations

import argparse

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

COMMAND = "plot"  # python -m research COMMAND


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m research {COMMAND}", description=__doc__.splitlines()[0])
    parser.add_argument("probes", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, default=Path("docs/probes_curves.png"))
    parser.add_argument("--x", choices=("step", "pairs"), default="step")
    parser.add_argument("--splits", default="train,val,test",
                        help="comma-separated curve keys to plot, one panel each (e.g. val,test,dev,plain)")
    args = parser.parse_args(argv)
    splits = args.splits.split(",")
    from pipeline.params import load_params
    default_batch = load_params(Path(__file__).resolve().parents[1] / "params.yaml").train.batch_size
    fig, axes = plt.subplots(1, len(splits), figsize=(4.4 * len(splits), 3.8), dpi=110, sharey=True)
    for path in args.probes:
        probe = json.loads(path.read_text())
        rows = [r for r in probe["curve"] if r["step"] > 0]
        batch = default_batch
        for item in probe.get("overrides", []):
            if item.startswith("train.batch_size="):
                batch = int(item.split("=", 1)[1])
        scale = batch if args.x == "pairs" else 1
        for ax, split in zip(axes, splits):
            ax.plot([r["step"] * scale for r in rows], [r[f"{split}_mae"] for r in rows], marker="o", label=probe["name"])
    names = {"train": "training pairs (no augmentation)", "val": "validation (seen categories)",
             "test": "test (unseen categories)", "dev": "development set (dev_pybullet)",
             "plain": "test objects, plain colours"}
    for ax, title in zip(axes, (names.get(s, s) for s in splits)):
        ax.set_title(title)
        ax.set_xlabel("training step" if args.x == "step" else "training pairs seen")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean angular error (deg)")
    axes[-1].legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
