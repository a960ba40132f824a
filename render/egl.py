"""Is an OpenGL offscreen platform usable? Checked before anything that would crash without one.

Without a loadable EGL, pyrender cannot create a context and Blender's Workbench engine
(and its GPU module) segfaults instead of raising, so both backends call these checks
first and turn a missing library into a clear error.
"""
from __future__ import annotations

import ctypes

# Names tried in order; tests replace them to simulate a machine without the library.
EGL_LIBRARIES: tuple[str, ...] = ("libEGL.so.1", "libEGL.so")
OSMESA_LIBRARIES: tuple[str, ...] = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")

EGL_HINT = ("install the EGL runtime (Debian/Ubuntu: apt-get install libegl1 libgl1-mesa-dri; "
            "with an NVIDIA GPU the driver's libEGL_nvidia)")
OSMESA_HINT = "install OSMesa (Debian/Ubuntu: apt-get install libosmesa6)"


class RendererUnavailable(RuntimeError):
    """No usable OpenGL platform for the requested backend; the message says what to install."""


def _load_first(names: tuple[str, ...]) -> tuple[ctypes.CDLL | None, str]:
    """The first library of ``names`` the dynamic loader opens (it searches the usual paths)."""
    errors = []
    for name in names:
        try:
            return ctypes.CDLL(name), ""
        except OSError as err:
            errors.append(f"{name}: {err}")
    return None, "; ".join(errors) or "no candidate library names"


def egl_problem(libraries: tuple[str, ...] | None = None) -> str | None:
    """None when libEGL loads and exports the core entry points, else why not."""
    lib, error = _load_first(EGL_LIBRARIES if libraries is None else libraries)
    if lib is None:
        return f"libEGL cannot be loaded ({error})"
    for symbol in ("eglGetProcAddress", "eglGetDisplay", "eglInitialize"):
        if not hasattr(lib, symbol):
            return f"libEGL lacks {symbol}"
    return None


def osmesa_problem(libraries: tuple[str, ...] | None = None) -> str | None:
    lib, error = _load_first(OSMESA_LIBRARIES if libraries is None else libraries)
    return None if lib is not None else f"libOSMesa cannot be loaded ({error})"


def require_egl(what: str, libraries: tuple[str, ...] | None = None) -> None:
    """Raise :class:`RendererUnavailable` naming ``what`` needs EGL when it cannot be loaded."""
    problem = egl_problem(libraries)
    if problem is not None:
        raise RendererUnavailable(f"{what} needs EGL for offscreen OpenGL, but {problem}. {EGL_HINT}. "
                                  "(Checked first because without EGL Blender's Workbench segfaults instead of raising.)")
