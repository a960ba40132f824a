"""Stage ``meshes``: index, validate and normalise the configured mesh set.

    python -m pipeline.stages.meshes [--params params.yaml] --out data/meshes

Writes ``OUT/index.parquet`` (and the procedural set's GLB files beside it).
"""
from __future__ import annotations

import logging
import sys

from pipeline.cli import add_path, stage_parser, start_stage, timed
from pipeline.meshsets.index import write_index
from pipeline.meshsets.loading import MeshSetError
from pipeline.meshsets.sources import build_index

log = logging.getLogger("pipeline.stages.meshes")
SECTIONS = ("meshes",)  # the params sections this stage reads (dvc.yaml: its params)


def main(argv=None) -> int:
    parser = stage_parser(__doc__.splitlines()[0])
    add_path(parser, "--out", "folder of the mesh index and the procedural set's GLB files")
    args, params = start_stage(parser, argv, SECTIONS)
    try:
        with timed(log, "meshes"):
            table = build_index(params.meshes, args.out)
    except MeshSetError as err:
        log.error("%s", err)
        return 2
    write_index(table, args.out / "index.parquet")
    log.info("wrote %s: %d objects in %d categories", args.out / "index.parquet", table.num_rows,
             len(set(table.column("category").to_pylist())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
