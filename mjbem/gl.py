"""Choosing MuJoCo's OpenGL backend before MuJoCo is imported.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported; after that the backend cannot
change. Every entry point of mjbem that renders (the main job, the environments, the rendering
examples) calls :func:`select_backend` before it imports MuJoCo: a user's ``MUJOCO_GL`` is kept;
on Linux with no display it picks EGL when ``libEGL`` is present, else OSMesa when ``libOSMesa``
is, and says which in :data:`CHOICE`. Importing this module imports nothing heavy.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

__all__ = ["select_backend", "CHOICE"]

#: What :func:`select_backend` did, in words (for the programs' output).
CHOICE = "not chosen yet"
_CHOSEN = ""        # the backend this module set, if any

# (MUJOCO_GL value, the shared library it needs), in the order tried on a headless machine
_HEADLESS_BACKENDS = (("egl", "EGL"), ("osmesa", "OSMesa"))


def select_backend() -> str:
    """Set ``MUJOCO_GL`` for offscreen rendering where it is unset; return a sentence saying what.

    Kept as it is when the user set ``MUJOCO_GL``, when MuJoCo is already imported (too late to
    change), on a machine with a display (MuJoCo's default, GLFW, works there) and off Linux.
    """
    global CHOICE, _CHOSEN
    given = os.environ.get("MUJOCO_GL")
    if _CHOSEN and given == _CHOSEN:
        return CHOICE                                  # chosen here before: say what was done
    if given:
        CHOICE = f"MUJOCO_GL={given} (set by the user)"
    elif "mujoco" in sys.modules:
        CHOICE = "MuJoCo's default (it was imported before a backend could be chosen)"
    elif not sys.platform.startswith("linux") or os.environ.get("DISPLAY") or os.environ.get(
            "WAYLAND_DISPLAY"):
        CHOICE = "MuJoCo's default (a display is present)"
    else:
        for backend, library in _HEADLESS_BACKENDS:
            if ctypes.util.find_library(library):
                os.environ["MUJOCO_GL"] = _CHOSEN = backend
                CHOICE = f"MUJOCO_GL={backend} (no display; lib{library} found)"
                break
        else:
            CHOICE = ("no offscreen backend: neither libEGL nor libOSMesa is installed "
                      "(apt-get install libegl1 or libosmesa6)")
    return CHOICE
