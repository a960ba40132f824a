"""Collect `dvc exp show --json` into a markdown table of unseen-category metrics.

    python -m scripts.exp_table [--json exps.json] > ablations.md

Without --json it runs `dvc exp show --json` itself. Columns: experiment, the params that
differ between experiments, then the model's test mAE, Acc@30, gain over canonical and val mAE
(metrics/headline.json).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys


def _flatten(data, prefix=""):
    out = {}
    for key, value in (data or {}).items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def rows_from(exps: list) -> list[dict]:
    """One row per experiment (and the baseline workspace/commit) of `dvc exp show --json`."""
    rows = []
    for commit in exps:
        for entry in [commit] + [e for group in commit.get("experiments") or [] for e in group.get("revs", [])]:
            data = entry.get("data") or {}
            params = _flatten((data.get("params") or {}).get("params.yaml", {}).get("data", {}))
            metrics = _flatten((data.get("metrics") or {}).get("metrics/headline.json", {}).get("data", {}))
            rows.append({"name": entry.get("name") or entry.get("rev", "")[:7], "params": params, "metrics": metrics})
    return rows


def table(rows: list[dict]) -> str:
    keys = sorted({k for r in rows for k in r["params"]})
    varying = [k for k in keys if len({json.dumps(r["params"].get(k)) for r in rows}) > 1]
    metric_keys = [("test.mae", "test mAE"), ("test.acc30", "Acc@30"), ("test.gain", "gain over canonical"),
                   ("val.mae", "val mAE")]
    header = ["experiment"] + varying + [label for _, label in metric_keys]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in rows:
        cells = [r["name"]] + [str(r["params"].get(k, "")) for k in varying]
        for key, _ in metric_keys:
            value = r["metrics"].get(key)
            cells.append("" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="a saved `dvc exp show --json` output (default: run it)")
    args = parser.parse_args(argv)
    text = open(args.json).read() if args.json else subprocess.run(
        ["dvc", "exp", "show", "--json"], capture_output=True, text=True, check=True).stdout
    print(table(rows_from(json.loads(text))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
