"""Sites on an organ's surface where a scripted instrument goes: the inferior border, and where
a parallel-jaw grasper takes it (the main job and the Retraction environment share them)."""

from __future__ import annotations

import numpy as np

__all__ = ["border_point", "grasp_site", "fine_surface", "JAW_LENGTH", "GRASP_DEPTH", "SLAB"]

#: The grasper's jaw length (m, ``models/instruments/grasper.xml``) and how far its jaws reach
#: over the organ's inferior border (m).
JAW_LENGTH = 0.02
GRASP_DEPTH = 0.006
#: Half-width (m) of the strip across the border in which :func:`border_point` looks on the fine
#: surface.
SLAB = 0.002


def border_point(vertices, free, x: float, surface=None) -> np.ndarray:
    """The free point of least y (an organ's inferior border, y being cranial) near ``x`` (m):
    ``(3,)``. Among the coarse ``vertices`` within 1 cm of ``x``; or, given the organ's fine
    ``surface``, among its vertices within :data:`SLAB` of ``x`` whose nearest coarse vertex is
    free (the same site on every coarse mesh: the coarse vertices' least-y one moved by up to
    8 mm along the border and 7 mm up it when the liver's mesh was rebuilt, and the grasper
    then met the border's face instead of closing on it).

    Parameters
    ----------
    vertices : (n, 3) float
        The organ's coarse vertices (m, world).
    free : (n,) bool
        Its free (not held) vertices.
    x : float
        Where along x (m).
    surface : (m, 3) float, optional
        The organ's fine surface vertices (m, world).
    """
    v = np.asarray(vertices, dtype=float)
    free = np.asarray(free, bool)
    if surface is not None:
        s = _free_surface(v, free, surface)
        cand = np.flatnonzero(np.abs(s[:, 0] - x) < SLAB)
        if not cand.size:
            raise ValueError(f"no free surface vertex within {SLAB * 1e3:g} mm of x = {x:.3f} m")
        return s[cand[np.argmin(s[cand, 1])]]
    cand = np.flatnonzero(free & (np.abs(v[:, 0] - x) < 0.01))
    if not cand.size:
        raise ValueError(f"no free vertex within 1 cm of x = {x:.3f} m")
    return v[cand[np.argmin(v[cand, 1])]]


def _free_surface(vertices, free, surface):
    """The fine ``surface`` vertices whose nearest coarse vertex is free."""
    from scipy.spatial import cKDTree

    s = np.asarray(surface, dtype=float)
    return s[free[cKDTree(vertices).query(s)[1]]]


def grasp_site(vertices, free, x: float, gap: float, surface=None) -> tuple[np.ndarray, np.ndarray]:
    """Where a parallel-jaw grasper approaching along +y grasps an organ's inferior border.

    The jaws (``JAW_LENGTH`` long, opened to ``gap``, the fixed jaw below) are centred on the
    border's mid-height near ``x`` and reach ``GRASP_DEPTH`` over it; with the organ's fine
    ``surface`` (m, world) both from it (:func:`border_point`).

    Returns
    -------
    border : (3,) float
        The border point (:func:`border_point`), m.
    hinge : (3,) float
        The grasper's origin there (the fixed jaw's inner face at the shaft end), m.
    """
    v = np.asarray(vertices, dtype=float)
    border = border_point(v, free, x, surface)
    pts = v if surface is None else np.asarray(surface, dtype=float)
    slab = (np.abs(pts[:, 0] - border[0]) < 0.006) & (pts[:, 1] <= border[1] + GRASP_DEPTH)
    mid = 0.5 * (pts[slab, 2].min() + pts[slab, 2].max())
    return border, np.array([border[0], border[1] + GRASP_DEPTH - JAW_LENGTH, mid - 0.5 * gap])


def fine_surface(plugin, organ: str) -> np.ndarray:
    """An organ's fine surface vertices at rest (m, world), for :func:`grasp_site`."""
    h = plugin.organs[organ]
    return h.coupling.to_world(np.asarray(h.organ.surfaces.fine.vertices, dtype=float))
