#!/usr/bin/env bash
# Install the Debian packages the renderers need, only when some are missing.
# pyrender needs EGL + Mesa's software rasteriser; bpy needs X11/GL client libraries even
# headless (without EGL its Workbench engine segfaults instead of raising). The Ray and
# multi-node tests run their clusters in a loopback-only network namespace: unshare
# (util-linux) and ip (iproute2). With --test also Chromium: tests/test_offline_plots.py opens the
# `dvc plots show` page in it, offline.
set -euo pipefail
packages=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libosmesa6
          libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libxcb1 libsm6 libxxf86vm1
          util-linux iproute2)
test_packages=()
[ "${1:-}" = "--test" ] && test_packages=(chromium)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "$(id -u)" -ne 0 ]; then
  # the browser test needs root for its network namespace and skips without it: no need to fail here
  for p in "${test_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" ||
      echo "note: $p is not installed (tests/test_offline_plots.py needs it, and root)" >&2
  done
else
  for p in "${test_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
fi
[ ${#missing[@]} -eq 0 ] && exit 0
echo "installing system packages: ${missing[*]}"
if [ "$(id -u)" -ne 0 ]; then
  echo "error: missing ${missing[*]}; run as root or: sudo apt-get install ${missing[*]}" >&2
  exit 1
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq --no-install-recommends "${missing[@]}"
