"""Measures of a triangle mesh: face and vertex normals, interior angles, mean curvature,
:func:`mesh_quality`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjbem.constants import TINY
from mjbem.surfaces.meshcheck import signed_volume

__all__ = ["MeshQuality", "mesh_quality", "face_normals", "vertex_normals", "corner_angles",
           "min_corner_angle", "mean_curvature"]


@dataclass(frozen=True)
class MeshQuality:
    """Size and triangle quality of a closed triangle mesh.

    Attributes
    ----------
    n_vertices, n_faces : int
    min_angle_deg : float
        Smallest interior triangle angle (degrees; 60 is equilateral).
    angle_p1_deg : float
        1st percentile of the per-triangle minimum angle (degrees).
    max_angle_deg : float
        Largest interior angle (degrees).
    mean_edge, min_edge, max_edge : float
        Edge lengths (m).
    area : float
        Surface area (m^2).
    volume : float
        Enclosed volume (m^3).
    euler : int
        Euler characteristic ``V - E + F`` (2 for a sphere-like surface).
    """

    n_vertices: int
    n_faces: int
    min_angle_deg: float
    angle_p1_deg: float
    max_angle_deg: float
    mean_edge: float
    min_edge: float
    max_edge: float
    area: float
    volume: float
    euler: int


def face_normals(v, f):
    """Unit normals ``(f, 3)`` and areas ``(f,)`` (m^2) of the faces ``f (f, 3)`` of vertices
    ``v (n, 3)``; a degenerate face gets a zero normal."""
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    twice_area = np.linalg.norm(n, axis=1)
    return n / np.maximum(twice_area, TINY)[:, None], 0.5 * twice_area


def vertex_normals(v, f):
    """Unit vertex normals ``(n, 3)``: the area-weighted mean of the faces' normals."""
    fn, area = face_normals(v, f)
    vn = np.zeros_like(v)
    np.add.at(vn, f.ravel(), np.repeat(fn * area[:, None], 3, axis=0))
    return vn / np.maximum(np.linalg.norm(vn, axis=1), TINY)[:, None]


def mean_curvature(v, f):
    """Mean curvature ``H = (k1 + k2) / 2`` at each vertex of a closed mesh, ``(n,)`` (1/m;
    positive where the surface is convex, ``1 / rho`` on a sphere of radius ``rho``).

    The cotangent Laplacian of the positions over the vertex's mixed Voronoi area,
    ``Delta x = -2 H n`` (Meyer, Desbrun, Schroeder and Barr 2003), read along the area-weighted
    vertex normal. A coarse mesh gives the curvature at its own scale (the bumps of a finer
    surface between its vertices are not in it).
    """
    v, f = np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64)
    laplacian = np.zeros_like(v)
    area = np.zeros(len(v))
    p = [v[f[:, k]] for k in range(3)]
    cots = []
    for k in range(3):
        u, w = p[(k + 1) % 3] - p[k], p[(k + 2) % 3] - p[k]
        cots.append(np.einsum("fi,fi->f", u, w) / np.maximum(np.linalg.norm(np.cross(u, w), axis=1), TINY))
    _, face_area = face_normals(v, f)
    obtuse = np.stack(cots, axis=1) < 0  # (f, 3): the corner's angle is over 90 degrees
    for k in range(3):  # the corner k's angle weighs the opposite edge (i, j)
        i, j = (k + 1) % 3, (k + 2) % 3
        d = p[j] - p[i]
        edge = d * (0.5 * cots[k])[:, None]
        np.add.at(laplacian, f[:, i], edge)
        np.add.at(laplacian, f[:, j], -edge)
        voronoi = np.einsum("fi,fi->f", d, d) * cots[k] / 8.0
        ok = ~obtuse.any(axis=1)
        np.add.at(area, f[ok, i], voronoi[ok])
        np.add.at(area, f[ok, j], voronoi[ok])
    bad = obtuse.any(axis=1)  # obtuse triangles: half their area to the obtuse corner
    for k in range(3):
        share = np.where(obtuse[bad, k], 0.5, 0.25) * face_area[bad]
        np.add.at(area, f[bad, k], share)
    return -0.5 * np.einsum("ni,ni->n", laplacian, vertex_normals(v, f)) / np.maximum(area, TINY)


def corner_angles(p0, p1, p2):
    """Interior angles (rad) at p0, p1, p2 of triangles given as corner arrays (..., 3)."""
    def at(x, y, z):
        u, w = y - x, z - x
        cos = np.einsum("...i,...i->...", u, w) / np.maximum(
            np.linalg.norm(u, axis=-1) * np.linalg.norm(w, axis=-1), TINY)
        return np.arccos(np.clip(cos, -1.0, 1.0))
    return at(p0, p1, p2), at(p1, p2, p0), at(p2, p0, p1)


def min_corner_angle(p0, p1, p2):
    """Smallest interior angle (rad) of triangles given as corner arrays (..., 3)."""
    a, b, c = corner_angles(p0, p1, p2)
    return np.minimum(np.minimum(a, b), c)


def mesh_quality(vertices, faces) -> MeshQuality:
    """Size and triangle quality of a closed mesh.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions (m).
    faces : (f, 3) int

    Returns
    -------
    MeshQuality
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    angle = np.degrees(np.stack(corner_angles(p0, p1, p2), axis=1))
    per_face_min = angle.min(axis=1)
    edges = np.unique(np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    _, area = face_normals(v, f)
    return MeshQuality(
        n_vertices=int(v.shape[0]),
        n_faces=int(f.shape[0]),
        min_angle_deg=float(per_face_min.min()),
        angle_p1_deg=float(np.percentile(per_face_min, 1)),
        max_angle_deg=float(angle.max()),
        mean_edge=float(length.mean()),
        min_edge=float(length.min()),
        max_edge=float(length.max()),
        area=float(area.sum()),
        volume=signed_volume(v, f),
        euler=int(v.shape[0] - edges.shape[0] + f.shape[0]),
    )
