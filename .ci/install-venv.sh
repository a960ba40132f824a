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
  # --compile-bytecode: what pip does by default. Without it every process compiles what it imports
  # (where PYTHONDONTWRITEBYTECODE is set, as in many CI images, every time: 2.5 s more per torch import).
  UV_FIND_LINKS=${UV_FIND_LINKS:-$links} "$venv/bin/uv" pip install -q --system-certs --compile-bytecode \
    --python "$venv/bin/python" -c constraints.txt -e "$package" && exit 0
  echo "uv failed (above): installing with pip" >&2
else
  echo "uv could not be installed: installing with pip" >&2
fi
exec "$venv/bin/python" -m pip install -q -c constraints.txt -e "$package"
