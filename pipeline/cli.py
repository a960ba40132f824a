"""What every stage entry point shares: ``--params``, logging, and timing."""
from __future__ import annotations

import argparse
import logging
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from pipeline.config import ParamsError
from pipeline.params import Params, load_params


def stage_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", default="params.yaml", help="params file (default: ./params.yaml)")
    return parser


def start_stage(parser: argparse.ArgumentParser, argv=None,
                sections: tuple[str, ...] = ()) -> tuple[argparse.Namespace, Params]:
    """Parse arguments, configure logging and load the validated params.

    ``sections`` are the params sections the stage reads (dvc.yaml lists them as its params);
    each must be present in the file.

    A params error ends the stage with its one-line message on stderr and exit code 2 (as
    argparse does for a bad argument), not a traceback.
    """
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return args, load_params(args.params, sections)
    except ParamsError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def add_path(parser: argparse.ArgumentParser, flag: str, help: str) -> None:
    """A required path argument: dvc.yaml's stage command passes it, so each path is declared once."""
    parser.add_argument(flag, type=Path, required=True, help=f"{help} (dvc.yaml names it)")


@contextmanager
def timed(log: logging.Logger, what: str):
    start = time.perf_counter()
    yield
    log.info("%s took %.1f s", what, time.perf_counter() - start)
