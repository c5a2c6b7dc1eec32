"""Small geometric queries the tasks need: rays against triangle meshes, points on polylines.

All arrays are in metres, world frame, float64.
"""

from __future__ import annotations

import numpy as np

from mjbem.constants import TINY

__all__ = ["ray_triangles", "segment_blocked", "drop_onto_surface", "polyline_closest"]

#: Rays are tested from this distance (m) past their origin and stop this much short of their
#: end point, so a target lying on a surface does not occlude itself.
RAY_EPSILON = 1.0e-4


def ray_triangles(origin, direction, vertices, faces) -> np.ndarray:
    """Distances along one ray to every triangle it crosses (Moller-Trumbore).

    Parameters
    ----------
    origin : (3,) float
        Ray origin (m).
    direction : (3,) float
        Ray direction (any length: distances are in units of its length).
    vertices : (n, 3) float
    faces : (f, 3) int

    Returns
    -------
    t : (f,) float
        Ray parameter of the hit on each face (``origin + t direction``), ``inf`` where the ray
        misses the face or runs parallel to it.
    """
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    tri = np.asarray(vertices, dtype=float)[np.asarray(faces)]
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - tri[:, 0]
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0)
    return np.where(hit, t, np.inf)


def segment_blocked(start, end, vertices, faces) -> bool:
    """Whether the straight segment ``start -> end`` crosses a triangle mesh.

    The segment's last :data:`RAY_EPSILON` metres are not tested, so a point on the mesh's own
    surface is not blocked by the face it lies on.
    """
    start = np.asarray(start, dtype=float)
    d = np.asarray(end, dtype=float) - start
    length = float(np.linalg.norm(d))
    if length <= 2 * RAY_EPSILON:
        return False
    t = ray_triangles(start, d, vertices, faces)
    lo, hi = RAY_EPSILON / length, 1.0 - RAY_EPSILON / length
    return bool(np.any((t > lo) & (t < hi)))


def drop_onto_surface(xy, vertices, faces, *, top: float = 10.0) -> np.ndarray:
    """The highest point of a mesh above each ``(x, y)``: vertical rays cast downwards.

    Parameters
    ----------
    xy : (m, 2) float
    vertices, faces
        The mesh (m).
    top : float
        Height (m) the rays start from.

    Returns
    -------
    points : (m, 3) float
        ``(x, y, z_top)``; ``z`` is NaN where the vertical line misses the mesh.
    """
    xy = np.atleast_2d(np.asarray(xy, dtype=float))
    out = np.empty((len(xy), 3))
    for k, (x, y) in enumerate(xy):
        t = ray_triangles((x, y, top), (0.0, 0.0, -1.0), vertices, faces)
        t = t[np.isfinite(t) & (t > 0)]
        out[k] = (x, y, top - t.min() if t.size else np.nan)
    return out


def polyline_closest(points, point):
    """Closest point of a polyline to a point, with its arc length.

    Parameters
    ----------
    points : (k, 3) float
        Polyline vertices, k >= 2.
    point : (3,) float

    Returns
    -------
    distance : float
        m.
    arc : float
        Arc length (m) from the first vertex to the closest point.
    closest : (3,) float
    tangent : (3,) float
        Unit direction of the closest segment.
    """
    P = np.asarray(points, dtype=float)
    a, b = P[:-1], P[1:]
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    s = np.clip(np.einsum("ij,ij->i", np.asarray(point) - a, ab) / np.maximum(L2, TINY), 0.0, 1.0)
    c = a + s[:, None] * ab
    dist = np.linalg.norm(c - point, axis=1)
    i = int(np.argmin(dist))
    seg = np.sqrt(L2)
    arc = float(seg[:i].sum() + s[i] * seg[i])
    return float(dist[i]), arc, c[i], ab[i] / max(seg[i], TINY)
