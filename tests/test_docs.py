"""The README stays a user's guide that is true: short, its two commands first, and every file,
module and docs page it names exists (so a rename cannot leave it stale)."""
from __future__ import annotations

import importlib.util
import re

from tests.dvc_stages import ROOT

README = (ROOT / "README.md").read_text()


def test_readme_is_short_and_starts_with_the_two_commands():
    assert len(README.splitlines()) <= 250
    block = re.search(r"```sh\n(.*?)```", README, re.S)[1].splitlines()
    assert [line.split()[:2] for line in block] == [["make", "repro"], ["make", "test"]]
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in ci  # CI runs the README's test command


def test_every_path_the_readme_names_exists():
    names = set(re.findall(r"`((?:docs|pipeline|sacpose|render|tests|bench|scripts|research|profiles|\.ci)/[^`\s*<>{}|]*)`", README))
    names |= set(re.findall(r"\]\(((?:docs)/[^)]+)\)", README))
    missing = sorted(n for n in names if not (ROOT / n.rstrip("/")).exists())
    assert names and missing == [], f"README names paths that do not exist: {missing}"


def test_every_module_the_readme_runs_exists():
    modules = set(re.findall(r"python -m ([a-z_][a-z_.]*)", README)) | set(re.findall(r"`((?:pipeline|sacpose)\.[a-z_.]+)`", README))
    modules = {m for m in modules if not m.endswith(".")}  # `python -m bench.<name>`: a pattern
    missing = sorted(m for m in modules if importlib.util.find_spec(m) is None)
    assert modules and missing == [], f"README runs modules that do not exist: {missing}"


def test_the_docs_pages_link_to_files_that_exist():
    missing = []
    for page in sorted((ROOT / "docs").glob("*.md")):
        for target in re.findall(r"\]\(([^)#:]+)\)", page.read_text()):
            if not (page.parent / target).exists() and not (ROOT / target).exists():
                missing.append(f"{page.name}: {target}")
    assert missing == []
