"""Measures of a triangle mesh: face and vertex normals, interior angles, :func:`mesh_quality`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mjbem.constants import TINY
from mjbem.surfaces.meshcheck import signed_volume

__all__ = ["MeshQuality", "mesh_quality", "face_normals", "vertex_normals", "corner_angles",
           "min_corner_angle"]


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
