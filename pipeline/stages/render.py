"""Stage ``render``: the mesh index's usable objects that the split uses -> view shards, masks, rotations.

    python -m pipeline.stages.render [--params params.yaml] [--part I/N] --index data/meshes/index.parquet
                              [--split data/split.json] --out data/views [--work DIR] [--workers W]
                              [--contact-sheet PNG]

Writes ``views-<object_id>.arrow`` per object, ``rejects/``, ``rejects.json`` and
``manifest.json`` under ``--out`` (layout: :mod:`pipeline.rendering.views`; the run: :mod:`pipeline.rendering.run`). With ``render.backend:
views_release`` the same pool imports Zero123 renders instead of rendering (the index then
lists uid folders; ``pipeline.formats.views_release``). Rerunning renders only
objects without a valid shard; ``--part I/N`` renders every N-th object from the I-th, and
folders of different parts merge by copying them together and running the stage once more
(it renders nothing and rewrites the manifest). ``render.executor`` says who renders: this
machine's processes (``pool``) or one Ray task per object on a Ray cluster (``ray``, see
:mod:`pipeline.rendering.executors`); the outputs are the same bytes either way. With ``--work DIR``
the shards are rendered and kept in DIR, and ``--out`` is rebuilt at the end as hard links
of the current set: DVC then needs no ``persist`` on ``--out`` to let an interrupted render
resume (dvc.yaml does this). With ``--split`` only the objects the split document uses are rendered
and listed (dvc.yaml does this too: with one training object a seen category, 477 of the embedded
set's 3720 objects are in no split); the work folder keeps the others' finished shards.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

from pipeline.cli import add_path, stage_parser, start_stage
from pipeline.meshsets.index import read_index
from pipeline.rendering.tasks import RenderError
from pipeline.rendering.run import publish_views, render_index, summary_line
from pipeline.rendering.units import parse_part
from pipeline.meshsets.splits import SPLIT_NAMES, SplitError, read_split
from pipeline.rendering.views import contact_sheet_from_views
from pipeline.formats.views_release import ViewsReleaseError, check_index_backend

log = logging.getLogger("pipeline.stages.render")
SECTIONS = ("render",)  # the params sections this stage reads (dvc.yaml: its params)


def split_objects(split_path: Path, rows: list[dict]) -> set[str]:
    """The object ids of every split of ``split_path``; each must be a usable object of the index ``rows``."""
    document = read_split(split_path)
    wanted = {object_id for name in SPLIT_NAMES for object_id in document["splits"][name]["objects"]}
    usable = {row["object_id"] for row in rows if row.get("status", "ok") == "ok"}
    unknown = sorted(wanted - usable)
    if unknown:
        raise SplitError(f"{split_path}: {len(unknown)} object(s) not usable in the mesh index, e.g. "
                         f"{', '.join(unknown[:3])} (the split is older than the index: rerun the split stage)")
    log.info("render: %d of the index's %d usable objects are in %s", len(wanted), len(usable), split_path)
    return wanted


def main(argv=None) -> int:
    parser = stage_parser(__doc__.splitlines()[0])
    parser.add_argument("--part", default="0/1", help="render every N-th object starting at I (default 0/1: all)")
    add_path(parser, "--index", "mesh index")
    add_path(parser, "--out", "output folder")
    parser.add_argument("--split", type=Path, default=None,
                        help="render only the objects of this split document (default: every object of the index)")
    parser.add_argument("--work", type=Path, default=None,
                        help="render into this folder (kept between runs) and publish --out from it")
    parser.add_argument("--workers", type=int, default=None, help="override render.workers (0 = cores)")
    parser.add_argument("--contact-sheet", type=Path, default=None, help="also write a contact sheet PNG here")
    args, params = start_stage(parser, argv, SECTIONS)
    try:
        part = parse_part(args.part)
    except ValueError as err:
        parser.error(str(err))
    if not args.index.is_file():
        log.error("%s: mesh index not found (run the meshes stage first)", args.index)
        return 2
    config = params.render
    workers = args.workers if args.workers not in (None, 0) else (config.workers or None)
    rows = read_index(args.index)
    try:
        check_index_backend(rows, config)
    except ViewsReleaseError as err:
        log.error("%s", err)
        return 2
    try:
        only = None if args.split is None else split_objects(args.split, rows)
    except SplitError as err:
        log.error("%s", err)
        return 2
    try:
        summary, manifest = render_index(rows, config, args.work or args.out, part, workers, only=only)
    except RenderError as err:
        log.error("%s", err)
        return 3
    if args.work is not None:
        publish_views(args.work, args.out, manifest)
    print(summary_line(summary, config.backend), flush=True)
    for object_id, reason in summary.rejects:
        log.info("rejected %s: %s", object_id, reason)
    log.info("manifest: %d of %d objects rendered, %d rejected, %d missing (%d views, %.1f MB)",
             manifest["rendered"], manifest["objects"], manifest["rejected"], manifest["missing"],
             manifest["rows"], manifest["bytes"] / 2**20)
    if args.contact_sheet is not None and manifest["shards"]:
        log.info("contact sheet: %s", contact_sheet_from_views(args.out, args.contact_sheet))
    return 0


if __name__ == "__main__":
    sys.exit(main())
