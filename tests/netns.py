"""Commands in a network namespace of their own, where loopback is the only interface.

Ray and torchrun bind to the machine's network interfaces; nothing in the tests may talk
to any address but loopback, so their tests run the cluster inside such a namespace
(``unshare -n``, root only). ``loopback_only_problem()`` says why that is not possible here.
"""
from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ENTER = "ip link set lo up && exec \"$@\""


def wrap(command: list[str]) -> list[str]:
    """``command`` run in a fresh network namespace with loopback up."""
    return ["unshare", "--net", "sh", "-c", ENTER, "sh", *command]


@functools.lru_cache(maxsize=1)
def loopback_only_problem() -> str | None:
    """None when :func:`wrap` works here, else why not."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (util-linux, iproute2) is not installed"
    probe = subprocess.run(wrap(["sh", "-c", "ip -o link | grep -cv ' lo:'"]), capture_output=True, text=True)
    if probe.returncode not in (0, 1) or probe.stdout.strip() != "0":
        return f"cannot make a loopback-only network namespace (needs root): {probe.stderr.strip()[:200]}"
    return None


def environment(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "COV_"))}
    env.update(PYTHONPATH=str(ROOT), PYOPENGL_PLATFORM="egl", RAY_USAGE_STATS_ENABLED="0",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}", **extra)
    return env
