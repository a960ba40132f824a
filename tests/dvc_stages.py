"""dvc.yaml as the tests read it: stages with ``${paths.*}`` resolved, and each stage's command."""
from __future__ import annotations

import re
import shlex
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def _resolve(value, variables: dict):
    if isinstance(value, str):
        def lookup(match):
            node = variables
            for part in match.group(1).split("."):
                node = node[part]
            return str(node)
        return re.sub(r"\$\{([\w.]+)\}", lookup, value)
    if isinstance(value, list):
        return [_resolve(v, variables) for v in value]
    if isinstance(value, dict):
        return {_resolve(k, variables): _resolve(v, variables) for k, v in value.items()}
    return value


def load_stages(root: Path = ROOT) -> dict:
    """The ``stages:`` of ``root/dvc.yaml`` with its ``vars`` substituted."""
    document = yaml.safe_load((root / "dvc.yaml").read_text())
    variables = {}
    for entry in document.get("vars", []):
        if isinstance(entry, dict):
            variables.update(entry)
    return _resolve(document["stages"], variables)


def stage_argv(name: str, root: Path = ROOT) -> list[str]:
    """The stage's command as dvc.yaml declares it, run by this interpreter."""
    argv = shlex.split(load_stages(root)[name]["cmd"])
    return [sys.executable if argv[0] == "python" else argv[0], *argv[1:]]


def paths_of(entries) -> list[str]:
    """Paths of a deps/outs/metrics/plots list (entries are a path or {path: options})."""
    return [next(iter(e)) if isinstance(e, dict) else e for e in entries or []]
