"""Stage ``meshes``: index, validate and normalise the configured mesh set.

    python -m pipeline.meshes [--params params.yaml]

Writes ``data/meshes/index.parquet`` (and the procedural set's GLB files beside it).
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from pipeline.cli import stage_parser, start_stage, timed
from pipeline.meshsets import MeshSetError, build_index, write_index

log = logging.getLogger("pipeline.meshes")
SECTIONS = ("meshes",)  # the params sections this stage reads (dvc.yaml: its params)
OUT_DIR = Path("data/meshes")


def main(argv=None) -> int:
    args, params = start_stage(stage_parser(__doc__.splitlines()[0]), argv, SECTIONS)
    try:
        with timed(log, "meshes"):
            table = build_index(params.meshes, OUT_DIR)
    except MeshSetError as err:
        log.error("%s", err)
        return 2
    write_index(table, OUT_DIR / "index.parquet")
    log.info("wrote %s: %d objects in %d categories", OUT_DIR / "index.parquet", table.num_rows,
             len(set(table.column("category").to_pylist())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
