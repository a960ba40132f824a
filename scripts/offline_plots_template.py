"""Write the offline HTML template of `dvc plots show` (.dvc/plots/offline.html).

    cd /tmp && npm pack vega@5.20.2 vega-lite@5.2.0 vega-embed@6.18.2
    python -m scripts.offline_plots_template /tmp/vega-5.20.2.tgz /tmp/vega-lite-5.2.0.tgz /tmp/vega-embed-6.18.2.tgz

DVC's own page loads Vega from a CDN, so on a machine without internet it stays blank. This
template inlines the three libraries (the versions DVC's page names, from the npm registry's
tarballs) and `.dvc/config` points `plots.html_template` at it, so `dvc plots show` works
offline as it is. Vega, Vega-Lite and vega-embed are BSD-3-Clause; their notices go in the page.
"""
from __future__ import annotations

import re
import sys
import tarfile
from pathlib import Path

OUT = Path(".dvc/plots/offline.html")
BUILDS = {"vega": "package/build/vega.min.js", "vega-lite": "package/build/vega-lite.min.js",
          "vega-embed": "package/build/vega-embed.min.js"}
PAGE = """<!DOCTYPE html>
<!-- dvc plots show: offline template, written by scripts/offline_plots_template.py; do not edit -->
<html>
<head>
    {{refresh_tag}}
    <meta charset="utf-8">
    <title>DVC Plot</title>
{scripts}
    <style>
        table {{ border-spacing: 15px; }}
    </style>
</head>
<body>
    {{plot_divs}}
</body>
</html>
"""


def read_library(tarball: Path) -> tuple[str, str, str]:
    """(name@version, licence text, minified build) from an npm tarball."""
    match = re.match(r"^(vega(?:-lite|-embed)?)-(\d+\.\d+\.\d+)\.tgz$", tarball.name)
    if not match:
        raise SystemExit(f"{tarball}: expected vega-X.Y.Z.tgz, vega-lite-X.Y.Z.tgz or vega-embed-X.Y.Z.tgz")
    name, version = match.groups()
    with tarfile.open(tarball) as archive:
        licence = archive.extractfile("package/LICENSE").read().decode()
        build = archive.extractfile(BUILDS[name]).read().decode()
    if "</script" in build:
        raise SystemExit(f"{tarball}: the build contains '</script', it cannot be inlined")
    return f"{name}@{version}", licence, build


def main(argv: list[str]) -> None:
    if len(argv) != 3:
        raise SystemExit(__doc__)
    libraries = [read_library(Path(p)) for p in argv]
    order = [lib for name in BUILDS for lib in libraries if lib[0].split("@")[0] == name]
    scripts = "\n".join(f"    <!-- {tag}\n{licence.strip()}\n    -->\n    <script>{build}</script>"
                        for tag, licence, build in order)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(PAGE.format(scripts=scripts))
    print(f"{OUT}: {', '.join(tag for tag, _, _ in order)} ({OUT.stat().st_size / 1e6:.2f} MB)")


if __name__ == "__main__":
    main(sys.argv[1:])
