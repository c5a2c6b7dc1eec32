"""Sites on an organ's surface where a scripted instrument goes: the inferior border, and where
a parallel-jaw grasper takes it (the main job and the Retraction environment share them)."""

from __future__ import annotations

import numpy as np

__all__ = ["border_point", "grasp_site", "JAW_LENGTH", "GRASP_DEPTH"]

#: The grasper's jaw length (m, ``models/instruments/grasper.xml``) and how far its jaws reach
#: over the organ's inferior border (m).
JAW_LENGTH = 0.02
GRASP_DEPTH = 0.006


def border_point(vertices, free, x: float) -> np.ndarray:
    """The free vertex of least y (an organ's inferior border, y being cranial) within 1 cm
    of ``x`` (m): ``(3,)``.

    Parameters
    ----------
    vertices : (n, 3) float
        The organ's coarse vertices (m, world).
    free : (n,) bool
        Its free (not held) vertices.
    x : float
        Where along x (m).
    """
    v = np.asarray(vertices, dtype=float)
    cand = np.flatnonzero(np.asarray(free, bool) & (np.abs(v[:, 0] - x) < 0.01))
    if not cand.size:
        raise ValueError(f"no free vertex within 1 cm of x = {x:.3f} m")
    return v[cand[np.argmin(v[cand, 1])]]


def grasp_site(vertices, free, x: float, gap: float) -> tuple[np.ndarray, np.ndarray]:
    """Where a parallel-jaw grasper approaching along +y grasps an organ's inferior border.

    The jaws (``JAW_LENGTH`` long, opened to ``gap``, the fixed jaw below) are centred on the
    border's mid-height near ``x`` and reach ``GRASP_DEPTH`` over it.

    Returns
    -------
    border : (3,) float
        The border point (:func:`border_point`), m.
    hinge : (3,) float
        The grasper's origin there (the fixed jaw's inner face at the shaft end), m.
    """
    v = np.asarray(vertices, dtype=float)
    border = border_point(v, free, x)
    slab = (np.abs(v[:, 0] - border[0]) < 0.006) & (v[:, 1] <= border[1] + GRASP_DEPTH)
    mid = 0.5 * (v[slab, 2].min() + v[slab, 2].max())
    return border, np.array([border[0], border[1] + GRASP_DEPTH - JAW_LENGTH, mid - 0.5 * gap])
