"""A params profile (``profiles/*.yaml``: only the keys it changes) applied to ``params.yaml``.

    dvc exp run $(python -m pipeline.profile profiles/paper.yaml)    # prints -S key=value ...
    python -m pipeline.profile profiles/paper.yaml --write params.yaml

Either way the values land in ``params.yaml``, the file DVC tracks, so ``dvc params diff``
and ``dvc exp show`` see every value a stage reads. Errors: one line, exit code 2.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import yaml

from pipeline.config import ParamsError
from pipeline.params import apply_profile, load_params, profile_overrides, read_params_mapping


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("profile", type=Path, help="profile overlay, e.g. profiles/paper.yaml")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"), help="base params file")
    parser.add_argument("--write", type=Path, help="write the merged params here instead of printing -S overrides")
    args = parser.parse_args(argv)
    try:
        load_params(args.params, profile=args.profile)  # validate the merged result first
        base, profile = read_params_mapping(args.params), read_params_mapping(args.profile)
    except ParamsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.write:
        merged = apply_profile(base, profile, str(args.profile))
        header = f"# params.yaml with {args.profile} applied (python -m pipeline.profile)\n"
        args.write.write_text(header + yaml.safe_dump(merged, sort_keys=False))
    else:
        print(" ".join(f"-S {shlex.quote(item)}" for item in profile_overrides(base, profile)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
