"""dvc.yaml declares, for every stage, the code it runs and the params it reads.

The code a stage runs is its module's import closure within the repository (followed with
``ast`` through every ``import`` the files hold, lazy ones inside functions included); every
file of it must lie in one of the stage's deps, or a change there would not rerun the stage.
"""
from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from tests.dvc_stages import ROOT, load_stages, paths_of

STAGES = load_stages()


def module_path(dotted: str, root: Path = ROOT) -> Path | None:
    """The repository file of module ``dotted`` (a package's ``__init__.py``), or None if it is not ours."""
    base = root.joinpath(*dotted.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _dotted(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, root: Path = ROOT) -> set[Path]:
    """The repository files ``path`` imports directly (with the packages they sit in)."""
    tree = ast.parse(path.read_text(), str(path))
    own = _dotted(path, root)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                module = ".".join(anchor + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            for alias in node.names:
                full = f"{module}.{alias.name}"
                if module_path(full, root) is not None:
                    names.append(full)
                else:
                    names.append(module)
                    init = module_path(module, root)
                    # a lazy package (PEP 562 __getattr__) may hand out any of its modules
                    if init is not None and init.name == "__init__.py" and "def __getattr__" in init.read_text():
                        names += [_dotted(p, root) for p in init.parent.glob("*.py")]
    files = set()
    for name in names:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__.py and a/b/__init__.py first
            found = module_path(".".join(parts[:i]), root)
            if found is not None:
                files.add(found)
    return files


def import_closure(module: str, root: Path = ROOT) -> set[Path]:
    """Every repository file that importing ``module`` (and calling into it) can run."""
    start = module_path(module, root)
    assert start is not None, module
    seen, todo = set(), [start]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        todo += imported_modules(path, root) - seen
    return seen


def stage_module(stage: dict) -> str:
    argv = stage["cmd"].split()
    return argv[argv.index("-m") + 1]


def uncovered(files: set[Path], deps: list[str], root: Path = ROOT) -> list[str]:
    def covered(rel: Path) -> bool:
        return any(rel == Path(d) or Path(d) in rel.parents for d in deps)
    return sorted(str(f.relative_to(root)) for f in files if not covered(f.relative_to(root)))


@pytest.mark.parametrize("name", sorted(STAGES))
def test_deps_cover_the_code_the_stage_runs(name):
    stage = STAGES[name]
    missing = uncovered(import_closure(stage_module(stage)), paths_of(stage.get("deps")))
    assert missing == [], f"dvc.yaml stage {name}: add to deps: {', '.join(missing)}"


CODE_PACKAGES = ("pipeline", "render", "sacpose")


def unused(files: set[Path], deps: list[str], root: Path = ROOT, packages=CODE_PACKAGES) -> list[str]:
    """Code deps (files, or folders of Python files) holding a module outside the closure ``files``."""
    closure = {f.relative_to(root) for f in files}
    extra = []
    for dep in deps:
        if Path(dep).parts[0] not in packages:
            continue  # data
        path = root / dep
        modules = [p.relative_to(root) for p in path.rglob("*.py")] if path.is_dir() else [Path(dep)]
        extra += [str(m) for m in modules if m not in closure and "__pycache__" not in m.parts]
    return sorted(extra)


@pytest.mark.parametrize("name", sorted(STAGES))
def test_deps_hold_no_code_the_stage_does_not_run(name):
    """The other half of equality: a dep outside the closure would rerun the stage for nothing."""
    stage = STAGES[name]
    extra = unused(import_closure(stage_module(stage)), paths_of(stage.get("deps")))
    assert extra == [], f"dvc.yaml stage {name}: remove from deps: {', '.join(extra)}"


def test_the_meshes_stage_does_not_depend_on_the_render_executors():
    closure = {p.relative_to(ROOT).as_posix() for p in import_closure(stage_module(STAGES["meshes"]))}
    assert "pipeline/rendering/executors.py" not in closure and "pipeline/meshsets/sources.py" in closure


@pytest.mark.parametrize("name", sorted(STAGES))
def test_params_cover_the_sections_the_stage_reads(name):
    stage = STAGES[name]
    declared = {str(p).split(".")[0] for p in stage.get("params", [])}
    reads = set(importlib.import_module(stage_module(stage)).SECTIONS)
    assert reads <= declared, f"dvc.yaml stage {name}: params lack {sorted(reads - declared)}"


def test_the_closure_follows_lazy_and_nested_imports(tmp_path):
    (tmp_path / "lib").mkdir()
    (tmp_path / "lib" / "__init__.py").write_text("def __getattr__(name):\n    pass\n")
    (tmp_path / "lib" / "a.py").write_text("X = 1\n")
    (tmp_path / "lib" / "b.py").write_text("def f():\n    from .c import Y\n")
    (tmp_path / "lib" / "c.py").write_text("Y = 2\n")
    (tmp_path / "app.py").write_text("import os\nfrom lib.b import f\n")
    (tmp_path / "lazy.py").write_text("from lib import X\n")
    rel = lambda files: sorted(str(p.relative_to(tmp_path)) for p in files)  # noqa: E731
    assert rel(import_closure("app", tmp_path)) == ["app.py", "lib/__init__.py", "lib/b.py", "lib/c.py"]
    assert rel(import_closure("lazy", tmp_path)) == ["lazy.py", "lib/__init__.py", "lib/a.py", "lib/b.py", "lib/c.py"]
    assert uncovered(import_closure("app", tmp_path), ["lib", "app.py"], tmp_path) == []
    assert uncovered(import_closure("app", tmp_path), ["lib/b.py", "app.py"], tmp_path) == ["lib/__init__.py", "lib/c.py"]
    code = ("lib", "app.py")  # a folder dep holding a module the closure lacks is reported, data is not
    assert unused(import_closure("app", tmp_path), ["lib", "app.py", "data"], tmp_path, code) == ["lib/a.py"]
    assert unused(import_closure("app", tmp_path), ["lib/b.py", "lib/c.py", "app.py"], tmp_path, code) == []
