"""Print the scoreboard of metrics/eval.json as a markdown table (what `make repro` ends with).

    python -m scripts.scoreboard [metrics/eval.json]
"""
import json
import sys
from pathlib import Path


def table(report: dict) -> str:
    lines = ["| split | method | pairs | mAE (deg) | median (deg) | Acc@15 | Acc@30 | mAE up to symmetry | AUROC@30 |",
             "|---|---|---|---|---|---|---|---|---|"]
    for split, methods in report.items():
        for method, s in methods.items():
            symmetric = f"{s['mae_sym_deg']:.1f}" if s.get("mae_sym_deg") is not None else "-"
            confidence = f"{s['auroc30']:.2f}" if s.get("auroc30") is not None else "-"
            lines.append(f"| {split} | {method} | {s['pairs']} | {s['mae_deg']:.1f} | {s['median_deg']:.1f} | "
                         f"{100 * s['acc15']:.1f}% | {100 * s['acc30']:.1f}% | {symmetric} | {confidence} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(json.loads(Path(sys.argv[1] if len(sys.argv) > 1 else "metrics/eval.json").read_text())))
