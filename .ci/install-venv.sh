#!/usr/bin/env bash
# Install the project into a venv from the lock: .ci/install-venv.sh VENV PACKAGE (e.g. ".[dev,ray]").
# uv installs it in about 20 s where pip takes about 150 (a cold cache, 2 cores). uv does not read
# pip's configuration, so pip's find-links (where a local torch wheel lies) are handed over, and it
# trusts the system's certificates as pip does (a proxy's CA lies there on some machines). Where uv
# cannot be installed, pip does the same install.
set -euo pipefail
venv=$1 package=$2
uv_version=0.13.15
if "$venv/bin/python" -m pip install -q "uv==$uv_version"; then
  links=$("$venv/bin/python" -m pip config list 2>/dev/null | sed -n "s/^[^=]*find-links='\(.*\)'$/\1/p" | head -1)
  if UV_FIND_LINKS=${UV_FIND_LINKS:-$links} "$venv/bin/uv" pip install -q --system-certs \
      --python "$venv/bin/python" -c constraints.txt -e "$package"; then
    # uv writes no bytecode, and where PYTHONDONTWRITEBYTECODE is set (many CI images) no process would
    # either: each would compile what it imports, every time (2.5 s more per torch import). Compiling all
    # of site-packages (--compile-bytecode) takes about 55 s on 2 cores for 20k modules; importing what the
    # stages and DVC import, with bytecode on, compiles the 2.3k they use in about 13 s. The Makefile
    # lets Python write the rest on first import.
    env -u PYTHONDONTWRITEBYTECODE PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}" "$venv/bin/python" - <<'PY'
import importlib, importlib.util
stages = ["meshes", "split", "render", "pack", "train", "eval_sets", "evaluate", "report", "gate"]
for name in [f"pipeline.stages.{s}" for s in stages] + ["dvc.cli", "dvc.repo.reproduce", "dvc.commands.repro"]:
    importlib.import_module(name)
for optional in ["dvc_s3", "ray", "pytest", "xdist"]:  # what the installed extras bring
    if importlib.util.find_spec(optional):
        importlib.import_module(optional)
PY
    exit 0
  fi
  echo "uv failed (above): installing with pip" >&2
else
  echo "uv could not be installed: installing with pip" >&2
fi
exec "$venv/bin/python" -m pip install -q -c constraints.txt -e "$package"
