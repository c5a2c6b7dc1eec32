"""Test session setup: offscreen rendering on a headless machine.

MuJoCo picks its GL backend from ``MUJOCO_GL`` when it is first imported, so this has to run
before any test module imports it.
"""

import os
import sys

if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:
    os.environ.setdefault("MUJOCO_GL", "egl")
