"""What every stage entry point shares: ``--params``, logging, and timing."""
from __future__ import annotations

import argparse
import logging
import time
from contextlib import contextmanager

from pipeline.params import Params, load_params


def stage_parser(description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--params", default="params.yaml", help="params file (default: ./params.yaml)")
    return parser


def start_stage(parser: argparse.ArgumentParser, argv=None) -> tuple[argparse.Namespace, Params]:
    """Parse arguments, configure logging and load the validated params."""
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return args, load_params(args.params)


@contextmanager
def timed(log: logging.Logger, what: str):
    start = time.perf_counter()
    yield
    log.info("%s took %.1f s", what, time.perf_counter() - start)
