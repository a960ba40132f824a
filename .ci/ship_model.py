"""Ship a gated retrain: a branch, GTO version tags and a pull request (the retrain workflow's last step).

    python .ci/ship_model.py [--base main] [--artifact sacpose] [--date YYYY-MM-DD]

Run in the workflow's checkout after the regression gate passed and the outputs were pushed to
the DVC remote. When the new ``dvc.lock`` differs from the base branch's and from the latest
shipped version's, it

1. commits ``dvc.lock``, ``metrics/`` and ``dvclive/`` (the git-tracked outputs: the headline,
   the plots) to a new branch ``retrain/<date>`` (``-2``, ``-3``... when that name is taken);
2. registers the next minor version of the artifact with GTO (``sacpose@vX.Y.0``; the first is
   ``v1.0.0``) and assigns it to the ``prod`` stage (``sacpose#prod#N``): annotated tags on
   that commit;
3. pushes the branch and both tags in one atomic push (all or nothing);
4. opens a pull request with the ``gh`` CLI (preinstalled on GitHub's runners; ``GH_TOKEN`` is the
   job's token) whose body is ``dvc metrics diff`` against the base branch and the scoreboard.

Nothing changed: a notice, no branch, no tag, no pull request. The model itself is in the DVC
remote already; ``dvc artifacts get REPO sacpose --stage prod`` fetches it by the tags.
"""
from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

TRACKED = ["dvc.lock", "metrics", "dvclive"]  # the git-tracked outputs a retrain changes
BOT_NAME, BOT_EMAIL = "sacpose-retrain[bot]", "sacpose-retrain@users.noreply.github.com"
BOT = ["-c", f"user.name={BOT_NAME}", "-c", f"user.email={BOT_EMAIL}"]


def git(*args: str, check: bool = True) -> str:
    result = subprocess.run(["git", *BOT, *args], capture_output=True, text=True)
    if check and result.returncode != 0:
        raise SystemExit(f"::error::git {' '.join(args)} failed: {result.stderr.strip()}")
    return result.stdout.strip()


def tool(*command: str) -> str:
    result = subprocess.run(list(command), capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"::error::{' '.join(command)} failed ({result.returncode}): "
                         f"{(result.stderr or result.stdout).strip()[-2000:]}")
    return result.stdout


def lock_at(ref: str) -> str | None:
    shown = subprocess.run(["git", "show", f"{ref}:dvc.lock"], capture_output=True, text=True)
    return shown.stdout if shown.returncode == 0 else None


def latest_version(artifact: str) -> str | None:
    """The highest registered version's tag of ``artifact`` (GTO's ordering), or None."""
    from gto.api import show
    from gto.exceptions import ArtifactNotFound
    try:
        rows = show(".", artifact, table=True)[0]
    except ArtifactNotFound:  # no version registered yet
        return None
    return rows[0]["ref"] if rows else None


def free_branch(date: str) -> str:
    taken = set(git("ls-remote", "--heads", "origin", f"retrain/{date}*").split())
    name, n = f"retrain/{date}", 1
    while f"refs/heads/{name}" in taken:
        n += 1
        name = f"retrain/{date}-{n}"
    return name


def pr_body(base: str, version: str, sha256: str) -> str:
    diff = tool("dvc", "metrics", "diff", "--md", f"origin/{base}")
    scoreboard = tool(sys.executable, "-m", "scripts.scoreboard")
    return (f"Scheduled retrain: model `{version}` (in `prod`), sha256 `{sha256}`.\n\n"
            f"## dvc metrics diff (vs {base})\n\n{diff.strip() or 'no metrics changed'}\n\n"
            f"## Scoreboard\n\n{scoreboard.strip()}\n\n"
            f"Fetch it: `dvc artifacts get <this repository> sacpose --rev {version.split('@')[1]}`\n")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", default="main", help="the default branch the pull request targets")
    parser.add_argument("--artifact", default="sacpose", help="artifact name in dvc.yaml")
    parser.add_argument("--stage", default="prod", help="GTO stage the new version is assigned to")
    parser.add_argument("--date", default=dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d"))
    args = parser.parse_args(argv)

    if not Path("dvc.lock").is_file() or not Path("models/sacpose.pt").is_file():
        raise SystemExit("::error::no dvc.lock or models/sacpose.pt here: ship after `dvc repro` and the gate")
    lock = Path("dvc.lock").read_text()
    shipped = latest_version(args.artifact)
    same_as = [ref for ref in (f"origin/{args.base}", shipped) if ref and lock_at(ref) == lock]
    if same_as:
        print(f"::notice::dvc.lock is the same as {same_as[0]}'s: nothing to ship (no branch, tag or pull request)")
        return 0
    model_path = Path("models/sacpose.pt")
    sha256 = hashlib.sha256(model_path.read_bytes()).hexdigest()
    headline = json.loads(Path("metrics/headline.json").read_text())
    branch = free_branch(args.date)
    for key, value in (("user.name", BOT_NAME), ("user.email", BOT_EMAIL)):  # GTO's tags need an identity in config
        git("config", "--local", key, value)
    git("switch", "-q", "-c", branch)
    git("add", "--", *[path for path in TRACKED if Path(path).exists()])
    test = headline.get("test", {})
    git("commit", "-q", "-m", f"retrain {args.date}: test mAE {test.get('mae', '?')} deg, Acc@30 {test.get('acc30', '?')}")
    # the first version is v1.0.0, each retrain after it the next minor version
    first_or_next = ["--bump-minor"] if shipped else ["--version", "v1.0.0"]
    tool("gto", "register", args.artifact, "HEAD", *first_or_next,
                "-m", f"scheduled retrain {args.date} (model sha256 {sha256})")
    version = next(tag for tag in git("tag", "--points-at", "HEAD").split() if tag.startswith(f"{args.artifact}@"))
    tool("gto", "assign", args.artifact, "--version", version.split("@")[1], "--stage", args.stage,
         "-m", f"gate passed on {args.date}")
    tags = [tag for tag in git("tag", "--points-at", "HEAD").split() if tag.startswith(args.artifact)]
    git("push", "-q", "--atomic", "origin", f"HEAD:refs/heads/{branch}", *[f"refs/tags/{tag}" for tag in tags])
    body = Path("retrain-pr.md")
    body.write_text(pr_body(args.base, version, sha256))
    url = tool("gh", "pr", "create", "--base", args.base, "--head", branch, "--title",
               f"Retrain {args.date}: {args.artifact} {version.split('@')[1]}", "--body-file", str(body)).strip()
    print(f"shipped {version} ({', '.join(tags)}) on {branch}; model sha256 {sha256}; pull request {url}")
    with open(os.environ.get("GITHUB_STEP_SUMMARY", "/dev/null"), "a") as summary:
        summary.write(f"\n## Shipped\n\n`{version}` in `{args.stage}` on `{branch}`: {url}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
