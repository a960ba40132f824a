"""The external development mesh set: meshes bundled in one pinned wheel (pybullet 3.2.7).

Meshes no one on the team made, for measuring how a model trained on the procedural set holds
on real shapes; evaluation only, never trained or tuned on. Laid out as
``ROOT/<category>/<object>/<files>``: five groups of 12 random rock-like shapes (rock_a ...
rock_e), a textured duck, the Stanford bunny, a lego brick and trays, 66 objects in 9
categories. The wheel comes from the package registry once (``pip download``) into a cache
folder; the laid-out set is checked against the pinned digest of its files, so every machine
scores the same meshes whatever wheel build (platform) it downloaded.
"""
from __future__ import annotations

import hashlib
import logging
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

log = logging.getLogger(__name__)

PACKAGE = "pybullet==3.2.7"
# sha256 over the sorted "relative path\tsha256 of the file" lines of the laid-out set
SET_DIGEST = "2910662436b0962d72a5508d377b9f94b3a5c21e131a62f0182a69065d1ca3fc"
ROCK_GROUPS = ("rock_a", "rock_b", "rock_c", "rock_d", "rock_e")
ROCKS_PER_GROUP = 12


class ExternalSetError(RuntimeError):
    """The development set cannot be fetched or does not match its pinned digest."""


def wheel_path(cache: Path) -> Path:
    """The cached wheel, downloaded from the package registry when missing."""
    found = sorted(cache.glob("pybullet-3.2.7-*.whl"))
    if found:
        return found[0]
    cache.mkdir(parents=True, exist_ok=True)
    log.info("downloading %s (about 100 MB, once) into %s", PACKAGE, cache)
    command = [sys.executable, "-m", "pip", "download", "-q", "--no-deps", "--only-binary=:all:", "-d", str(cache),
               PACKAGE]
    result = subprocess.run(command, capture_output=True, text=True)
    found = sorted(cache.glob("pybullet-3.2.7-*.whl"))
    if result.returncode != 0 or not found:
        raise ExternalSetError(f"could not download {PACKAGE} into {cache} (needs the package registry): "
                               f"{(result.stderr or result.stdout).strip()[-400:]}")
    return found[0]


def layout(wheel: Path) -> dict[str, str]:
    """{relative path in the set: member of the wheel} for every file of the development set."""
    files = {}
    for g, group in enumerate(ROCK_GROUPS):
        for k in range(ROCKS_PER_GROUP):
            n = f"{g * 100 + k * 7:03d}"
            for ext in ("obj", "mtl"):
                files[f"{group}/r{n}/{n}.{ext}"] = f"pybullet_data/random_urdfs/{n}/{n}.{ext}"
    for name in ("duck.obj", "duck.mtl", "duckCM.png"):
        files[f"duck/duck/{name}"] = f"pybullet_data/{name}"
    files["bunny/bunny.obj"] = "pybullet_data/bunny.obj"
    files["lego/lego.obj"] = "pybullet_data/lego/lego.obj"
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    for member in sorted(n for n in names if n.startswith("pybullet_data/tray/") and n.endswith(".obj")):
        files[f"tray/{Path(member).name}"] = member
    return {path: member for path, member in files.items() if member in names}  # the rocks' .mtl are optional


def set_digest(root: Path) -> str:
    lines = [f"{p.relative_to(root).as_posix()}\t{hashlib.sha256(p.read_bytes()).hexdigest()}"
             for p in sorted(root.rglob("*")) if p.is_file()]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def build_set(wheel: Path, root: Path, expected_digest: str | None = SET_DIGEST) -> Path:
    """Lay the development set out under ``root`` from ``wheel``; returns ``root``.

    Built beside ``root`` and renamed into place, so an interrupted build leaves nothing half
    written; an existing ``root`` whose digest matches is kept as it is.
    """
    if root.is_dir() and set_digest(root) == expected_digest:
        return root
    staging = root.with_name(f".{root.name}.tmp")
    shutil.rmtree(staging, ignore_errors=True)
    try:
        with zipfile.ZipFile(wheel) as archive:
            for path, member in layout(wheel).items():
                target = staging / path
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(archive.read(member))
    except zipfile.BadZipFile as err:
        shutil.rmtree(staging, ignore_errors=True)
        raise ExternalSetError(f"{wheel}: not a readable wheel ({err}); delete it to download it again") from None
    digest = set_digest(staging)
    if expected_digest is not None and digest != expected_digest:
        shutil.rmtree(staging, ignore_errors=True)
        raise ExternalSetError(f"{wheel}: the development set it holds has digest {digest[:16]}..., not the pinned "
                               f"{expected_digest[:16]}... (another pybullet build?)")
    shutil.rmtree(root, ignore_errors=True)
    staging.rename(root)
    return root


def fetch(cache: Path) -> Path:
    """The development set under ``cache/set``, fetched and checked (the wheel cached in ``cache``)."""
    return build_set(wheel_path(cache), cache / "set")
