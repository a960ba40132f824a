"""What every stage entry point shares: ``--params``, logging, and timing."""
from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable

from pipeline.config import ParamsError
from pipeline.inert import warn_inert
from pipeline.params import Params, load_params


def stage_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", default="params.yaml", help="params file (default: ./params.yaml)")
    return parser


def start_stage(parser: argparse.ArgumentParser, argv=None,
                sections: tuple[str, ...] = ()) -> tuple[argparse.Namespace, Params]:
    """Parse arguments, configure logging and load the validated params.

    ``sections`` are the params sections the stage reads (dvc.yaml lists them as its params);
    each must be present in the file. Their keys that the other settings make inert are named in
    one warning line (:mod:`pipeline.inert`).

    A params error ends the stage with its one-line message on stderr and exit code 2 (as
    argparse does for a bad argument), not a traceback.
    """
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        params = load_params(args.params, sections)
    except ParamsError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
    warn_inert(params, tuple(s.split(".")[0] for s in sections), logging.getLogger("pipeline.params"))
    warn_native_numpy(logging.getLogger("pipeline.cli"))
    return args, params


def numpy_dispatches_avx512() -> bool:
    """Whether this process's numpy runs its AVX-512 kernels (the package's cap did not take: numpy came first)."""
    from numpy.core._multiarray_umath import __cpu_features__  # numpy 1.26 (the pinned one)
    return bool(__cpu_features__.get("AVX512F"))


def warn_native_numpy(log: logging.Logger) -> None:
    """One warning where numpy uses AVX-512: this stage's bytes may then differ from another machine's."""
    if numpy_dispatches_avx512():
        log.warning("numpy runs its AVX-512 kernels here (it was imported before pipeline, or "
                    "NPY_DISABLE_CPU_FEATURES is set without them): outputs may differ in the last bits from "
                    "another machine's; start the stage with python -m pipeline.stages.<name> for the same bytes")


def add_path(parser: argparse.ArgumentParser, flag: str, help: str) -> None:
    """A required path argument: dvc.yaml's stage command passes it, so each path is declared once."""
    parser.add_argument(flag, type=Path, required=True, help=f"{help} (dvc.yaml names it)")


def path_field(help: str) -> Any:
    """A field of a stage's paths dataclass: one required ``--name`` argument (see :func:`add_paths`)."""
    return dataclasses.field(metadata={"help": help})


def add_paths(parser: argparse.ArgumentParser, paths_cls: type) -> None:
    """One required argument per field of ``paths_cls`` (``test_shards`` -> ``--test-shards``)."""
    for f in dataclasses.fields(paths_cls):
        add_path(parser, "--" + f.name.replace("_", "-"), f.metadata.get("help", f.name))


def read_paths(args: argparse.Namespace, paths_cls: type) -> Any:
    return paths_cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(paths_cls)})


def run_stage(description: str, paths_cls: type, sections: tuple[str, ...], run: Callable[[Params, Any], Any],
              log: logging.Logger, argv=None) -> int:
    """The whole entry point of a stage whose arguments are its paths: parse, load params, run, time."""
    parser = stage_parser(description)
    add_paths(parser, paths_cls)
    args, params = start_stage(parser, argv, sections)
    with timed(log, log.name.rpartition(".")[2]):
        run(params, read_paths(args, paths_cls))
    return 0


@contextmanager
def timed(log: logging.Logger, what: str):
    start = time.perf_counter()
    yield
    log.info("%s took %.1f s", what, time.perf_counter() - start)
