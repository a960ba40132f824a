"""Stage ``pack``: rendered views + split -> query/reference pairs in Arrow shards.

    python -m pipeline.stages.pack [--params params.yaml] --views data/views --split data/split.json --out data/shards

Writes ``data/shards/{train,val,test}/`` (layout and its reasons: ``pipeline.pairs.shards``).
Pairs come from ``pipeline.pairs.selection``; test and val pairs get their fixed perturbations here,
drawn from ``pack.seed``. Same inputs and params give byte-identical shards.
"""
from __future__ import annotations

import logging
import sys


from pipeline.cli import add_path, stage_parser, start_stage, timed
from pipeline.meshsets.splits import SplitError
from pipeline.pairs.packing import PackError, pack

log = logging.getLogger("pipeline.stages.pack")
SECTIONS = ("pack",)  # the params sections this stage reads (dvc.yaml: its params)


# --- the rendered views --------------------------------------------------------------------


# --- backgrounds ---------------------------------------------------------------------------


# --- packing one split ---------------------------------------------------------------------


def main(argv=None) -> int:
    parser = stage_parser(__doc__.splitlines()[0])
    add_path(parser, "--views", "render output folder")
    add_path(parser, "--split", "split document")
    add_path(parser, "--out", "folder for {train,val,test}/")
    args, params = start_stage(parser, argv, SECTIONS)
    try:
        with timed(log, "pack"):
            pack(args.views, args.split, params.pack, args.out)
    except (PackError, SplitError) as err:
        log.error("%s", err)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
