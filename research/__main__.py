"""python -m research {train,plot,profile,confidence,compare,errors,turns} ...: the research probes behind docs/probes.md.

    train    train params.yaml (with -S overrides) for some steps, scoring fixed subsets: a learning curve
    plot     learning curves of several probes side by side
    profile  where a training step's time goes (loader, forward, backward, optimiser; top operators)
    confidence  which per-pair signals predict the error (logistic fits on validation, AUROC per set)
    compare  two runs' errors on the same pairs: the difference per set, with a bootstrap interval over objects
    errors   what kind of wrong a run's answers are: error bands per set, and whether the large ones are in-plane turns
    turns    canonical-turn estimators screened by the canonical baseline alone, beside the world-up and key-light oracles
"""
from __future__ import annotations

import importlib
import sys

COMMANDS = {"train": "research.train_probe", "plot": "research.plot_curves", "profile": "research.step_profile",
            "confidence": "research.confidence_probe", "compare": "research.compare_runs",
            "errors": "research.error_modes", "turns": "research.turn_screen"}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        print(__doc__, file=sys.stderr)
        return 2
    return importlib.import_module(COMMANDS[argv[0]]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
