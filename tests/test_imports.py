"""The repository's imports point one way: no module imports itself back, however indirectly.

The graph is every import a file holds (``tests.test_stage_deps.imported_modules``: function-level
ones included, a package's ``__init__`` with its modules), over pipeline/, render/, sacpose/,
scripts/, research/, bench/ and tests/. ``render`` and ``sacpose`` are libraries of their own: they never
import each other or ``pipeline``.
"""
from __future__ import annotations

from pathlib import Path

from tests.dvc_stages import ROOT
from tests.test_stage_deps import _dotted, import_closure, imported_modules

PACKAGES = ("pipeline", "render", "sacpose", "scripts", "research", "bench", "tests")


def import_graph(root: Path = ROOT, packages=PACKAGES) -> dict[Path, set[Path]]:
    files = [p for package in packages for p in sorted((root / package).rglob("*.py")) if "__pycache__" not in p.parts]
    return {path: imported_modules(path, root) - {path} for path in files}


def find_cycle(graph: dict[Path, set[Path]]) -> list[Path] | None:
    """One cycle of the graph as [a, b, ..., a], or None (an iterative depth-first search)."""
    state: dict[Path, int] = {}  # 1: on the current path, 2: finished
    for start in graph:
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph[start]))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt) and nxt in graph:
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph[nxt])))
    return None


def test_no_import_cycle_anywhere():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(_dotted(p, ROOT) for p in cycle)


def test_the_libraries_never_import_the_pipeline_or_each_other():
    for library, forbidden in (("render", ("pipeline", "sacpose")), ("sacpose", ("pipeline", "render"))):
        for path in sorted((ROOT / library).rglob("*.py")):
            reached = {_dotted(p, ROOT).split(".")[0] for p in import_closure(_dotted(path, ROOT))}
            assert not reached & set(forbidden), f"{path.relative_to(ROOT)} imports {sorted(reached & set(forbidden))}"


def test_the_cycle_finder_finds_a_lazy_cycle_and_passes_a_tree(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("from pkg.b import f\n")
    (tmp_path / "pkg" / "b.py").write_text("def f():\n    from pkg.c import g\n")
    (tmp_path / "pkg" / "c.py").write_text("import os\n")
    assert find_cycle(import_graph(tmp_path, ("pkg",))) is None
    (tmp_path / "pkg" / "c.py").write_text("def g():\n    from pkg import a\n")
    cycle = find_cycle(import_graph(tmp_path, ("pkg",)))
    assert cycle is not None and [p.name for p in cycle] == ["a.py", "b.py", "c.py", "a.py"]
