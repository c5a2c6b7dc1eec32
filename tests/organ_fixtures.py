"""Small organs and scenes for the coupling tests: an organ-like body and a thin plate.

The builders live in :mod:`mjbem.reference.scenes` (the hard-case matrix uses them too); this module
keeps the names the tests import.
"""

from __future__ import annotations

from mjbem.reference.scenes import (  # noqa: F401  (re-exported for the tests)
    FREE_PROBE,
    MOCAP_PROBE,
    PROBE_RADIUS,
    SLIDE_PROBE,
    organ_like_organ,
    particle_surfaces,
    plate_organ,
    probe_scene,
    top_point,
    warnings,
)
