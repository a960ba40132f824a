"""Which model version is in production, why, and its metrics (GTO's tags, read back).

    python -m scripts.model_registry                      # this clone (fetch the tags first: git fetch --tags)
    python -m scripts.model_registry --repo URL [--stage prod]

The retrain workflow (.ci/ship_model.py) tags every gated model: ``sacpose@vX.Y.Z`` registers a
version on the commit of its ``dvc.lock``, ``sacpose#prod#N`` assigns it to ``prod``. This prints
the version in the stage, the tag's message (why it is there: the gate it passed), its commit
and branch, the headline metrics committed with it (``metrics/headline.json`` at that commit),
and every registered version. ``--repo URL`` reads a remote repository from a bare clone in a
temporary folder. The model itself: ``dvc artifacts get URL sacpose --stage prod``.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def git(repo: Path, *args: str) -> str:
    result = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"git {' '.join(args)} in {repo}: {result.stderr.strip()}")
    return result.stdout.strip()


def flatten(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        out.update(flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
    return out


def describe(repo: Path, artifact: str, stage: str) -> str:
    from gto.api import show
    from gto.exceptions import ArtifactNotFound
    try:
        versions = show(str(repo), artifact, table=True)[0]
    except ArtifactNotFound:
        raise SystemExit(f"{repo}: no version of '{artifact}' is registered (no {artifact}@v* tag)")
    in_stage = [row for row in versions if stage in str(row.get("stage", "")).split(",")]
    lines = []
    if not in_stage:
        lines.append(f"{artifact}: no version in '{stage}'")
    else:
        row = in_stage[0]
        assignment = git(repo, "for-each-ref", "--sort=-creatordate", "--count=1", "--format=%(refname:short)",
                         f"refs/tags/{artifact}#{stage}*")
        commit = git(repo, "rev-list", "-n", "1", row["ref"])
        branches = git(repo, "branch", "-a", "--contains", commit, "--format=%(refname:short)").split()
        lines += [f"{artifact} in {stage}: {row['version']} (tag {assignment}, registered {row['created_at']:%Y-%m-%d %H:%M} UTC)",
                  f"  why: {git(repo, 'tag', '-l', '--format=%(contents:subject)', assignment) or '-'}; "
                  f"{git(repo, 'tag', '-l', '--format=%(contents:subject)', row['ref']) or '-'}",
                  f"  commit {commit[:12]}{' on ' + ', '.join(branches) if branches else ''}: "
                  f"{git(repo, 'log', '-1', '--format=%s', commit)}"]
        shown = subprocess.run(["git", "-C", str(repo), "show", f"{commit}:metrics/headline.json"],
                               capture_output=True, text=True)
        metrics = flatten(json.loads(shown.stdout)) if shown.returncode == 0 else {}
        lines.append("  metrics: " + (", ".join(f"{k} {v}" for k, v in metrics.items()) or "none committed"))
    lines.append("versions: " + ", ".join(f"{row['version']}{' (' + row['stage'] + ')' if row.get('stage') else ''}"
                                         for row in versions))
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", default=".", help="a clone (default: this one) or a git URL")
    parser.add_argument("--artifact", default="sacpose")
    parser.add_argument("--stage", default="prod")
    args = parser.parse_args(argv)
    if Path(args.repo).is_dir() and (Path(args.repo) / ".git").exists():
        print(describe(Path(args.repo), args.artifact, args.stage))
        return 0
    with tempfile.TemporaryDirectory(prefix="sacpose-registry-") as tmp:
        clone = Path(tmp) / "repo.git"
        result = subprocess.run(["git", "clone", "-q", "--bare", args.repo, str(clone)], capture_output=True, text=True)
        if result.returncode != 0:
            raise SystemExit(f"cannot clone {args.repo}: {result.stderr.strip()}")
        print(describe(clone, args.artifact, args.stage))
    return 0


if __name__ == "__main__":
    sys.exit(main())
