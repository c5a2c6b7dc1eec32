"""Sites on an organ's surface where a scripted instrument goes: the inferior border, and where
a parallel-jaw grasper takes it (the main job and the Retraction environment share them)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["border_point", "grasp_site", "fine_surface", "FineSurface", "JAW_LENGTH", "GRASP_DEPTH", "SLAB"]

#: The grasper's jaw length (m, ``models/instruments/grasper.xml``) and how far its jaws reach
#: over the organ's inferior border (m).
JAW_LENGTH = 0.02
GRASP_DEPTH = 0.006
#: Half-width (m) of the strip across the border in which :func:`border_point` looks on the fine
#: surface.
SLAB = 0.002


class FineSurface(NamedTuple):
    """An organ's fine surface for :func:`border_point` and :func:`grasp_site`
    (:func:`fine_surface`)."""

    vertices: np.ndarray      # (m, 3) float, m, world, at rest
    free: np.ndarray          # (m,) bool: its nearest coarse vertex is free


def border_point(vertices, free, x: float, surface: FineSurface | None = None) -> np.ndarray:
    """The free point of least y (an organ's inferior border, y being cranial) near ``x`` (m):
    ``(3,)``. Among the coarse ``vertices`` within 1 cm of ``x``; or, given the organ's fine
    ``surface``, among its free vertices within :data:`SLAB` of ``x`` (the same site on every
    coarse mesh: the coarse vertices' least-y one moved by up to 8 mm along the border and
    7 mm up it when the liver's mesh was rebuilt, and the grasper then met the border's face
    instead of closing on it).

    Parameters
    ----------
    vertices : (n, 3) float
        The organ's coarse vertices (m, world).
    free : (n,) bool
        Its free (not held) vertices.
    x : float
        Where along x (m).
    surface : FineSurface, optional
        The organ's fine surface (:func:`fine_surface`).
    """
    if surface is not None:
        s = surface.vertices
        cand = np.flatnonzero(surface.free & (np.abs(s[:, 0] - x) < SLAB))
        if not cand.size:
            raise ValueError(f"no free surface vertex within {SLAB * 1e3:g} mm of x = {x:.3f} m")
        return s[cand[np.argmin(s[cand, 1])]]
    v = np.asarray(vertices, dtype=float)
    cand = np.flatnonzero(np.asarray(free, bool) & (np.abs(v[:, 0] - x) < 0.01))
    if not cand.size:
        raise ValueError(f"no free vertex within 1 cm of x = {x:.3f} m")
    return v[cand[np.argmin(v[cand, 1])]]


def grasp_site(vertices, free, x: float, gap: float,
               surface: FineSurface | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where a parallel-jaw grasper approaching along +y grasps an organ's inferior border.

    The jaws (``JAW_LENGTH`` long, opened to ``gap``, the fixed jaw below) are centred on the
    border's mid-height near ``x`` and reach ``GRASP_DEPTH`` over it; with the organ's fine
    ``surface`` both from it (:func:`border_point`).

    Returns
    -------
    border : (3,) float
        The border point (:func:`border_point`), m.
    hinge : (3,) float
        The grasper's origin there (the fixed jaw's inner face at the shaft end), m.
    """
    v = np.asarray(vertices, dtype=float)
    border = border_point(v, free, x, surface)
    pts = v if surface is None else surface.vertices
    slab = (np.abs(pts[:, 0] - border[0]) < 0.006) & (pts[:, 1] <= border[1] + GRASP_DEPTH)
    mid = 0.5 * (pts[slab, 2].min() + pts[slab, 2].max())
    return border, np.array([border[0], border[1] + GRASP_DEPTH - JAW_LENGTH, mid - 0.5 * gap])


def fine_surface(plugin, organ: str) -> FineSurface:
    """An organ's fine surface at rest (world), each vertex free where its nearest coarse
    vertex is: computed once, read by every :func:`border_point` call (an environment asks
    for hundreds of border points while it chooses its targets)."""
    from scipy.spatial import cKDTree

    h = plugin.organs[organ]
    surfaces = h.organ.surfaces
    fine = np.asarray(surfaces.fine.vertices, dtype=float)
    nearest = cKDTree(np.asarray(surfaces.coarse.vertices, dtype=float)).query(fine)[1]
    return FineSurface(h.coupling.to_world(fine), ~np.asarray(h.organ.fixed, bool)[nearest])
