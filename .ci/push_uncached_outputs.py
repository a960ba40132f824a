"""Push the `cache: false` outputs of the current pipeline to the DVC remote.

    python scripts/push_uncached_outputs.py [-r REMOTE]

`dvc push --run-cache` pushes run-cache entries and cached outputs only, but a run-cache
entry of a stage with `cache: false` outputs (the metrics and plots committed to git) needs
those too: DVC copies them into the local cache when it saves the entry, and another
machine restoring the stage fetches them from the remote. Without this push, `dvc repro`
there reruns train, evaluate and report instead of restoring them.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dvc.repo import Repo
from dvc_data.hashfile.hash_info import HashInfo


def uncached_output_hashes(repo: Repo) -> set:
    """The objects of every `cache: false` output, a folder's files with its listing."""
    hashes = set()
    for stage in repo.index.stages:
        for out in stage.outs:
            if out.use_cache or not out.hash_info:
                continue
            hashes.add(out.hash_info)
            if out.hash_info.isdir:  # pushing a listing does not push the files it lists
                listing = Path(repo.cache.local.oid_to_path(out.hash_info.value))
                hashes.update(HashInfo(out.hash_info.name, entry["md5"]) for entry in json.loads(listing.read_text()))
    return hashes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-r", "--remote", default=None)
    args = parser.parse_args(argv)
    with Repo() as repo:
        hashes = uncached_output_hashes(repo)
        result = repo.cloud.push(hashes, remote=args.remote)
    print(f"cache: false outputs: {len(hashes)} objects, {len(result.transferred)} transferred, "
          f"{len(result.failed)} failed")
    return 1 if result.failed else 0


if __name__ == "__main__":
    sys.exit(main())
