"""Stage ``split``: hold out unseen test categories and seen-category validation objects.

    python -m pipeline.stages.split [--params params.yaml] --index data/meshes/index.parquet --out data/split.json

Reads the mesh index (``ok`` rows only), writes ``data/split.json`` (see ``pipeline.meshsets.splits``).
"""
from __future__ import annotations

import logging
import sys

from pipeline.cli import add_path, stage_parser, start_stage, timed
from pipeline.meshsets.index import read_index
from pipeline.meshsets.splits import SplitError, make_split, write_split

log = logging.getLogger("pipeline.stages.split")
SECTIONS = ("split",)  # the params sections this stage reads (dvc.yaml: its params)


def main(argv=None) -> int:
    parser = stage_parser(__doc__.splitlines()[0])
    add_path(parser, "--index", "mesh index to split")
    add_path(parser, "--out", "split document to write")
    args, params = start_stage(parser, argv, SECTIONS)
    if not args.index.is_file():
        log.error("%s: mesh index not found (run `python -m pipeline.stages.meshes` first)", args.index)
        return 2
    try:
        with timed(log, "split"):
            document = make_split(read_index(args.index), params.split)
    except SplitError as err:
        log.error("%s", err)
        return 2
    write_split(document, args.out)
    for name, counts in document["counts"].items():
        log.info("%s: %d objects in %d categories (%s)", name, counts["objects"], counts["categories"],
                 ", ".join(document["splits"][name]["categories"]))
    if document["left_out_objects"]:
        # A warning, not info: the cap suits the embedded set (assemblies carry the training), and a
        # mesh set of your own trains on every object only with the cap off.
        log.warning("left out: %d objects of seen categories beyond split.train_objects_per_category=%d "
                    "(0 trains on every object)", document["left_out_objects"],
                    params.split.train_objects_per_category)
    log.info("wrote %s (digest %s)", args.out, document["digest"][:12])
    return 0


if __name__ == "__main__":
    sys.exit(main())
