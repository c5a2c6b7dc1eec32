"""Closed test and demo surfaces with good triangles: geodesic spheres and an organ-like body.

These are exact, parameterised shapes used by the tests, the benchmarks and the static demo. Organ
models reconstructed from segmentation volumes live in :mod:`mjbem.surfaces.build` and ``models/``.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import sparse

__all__ = ["geodesic_sphere", "organ_like", "organ_like_normals", "organ_like_parameters", "organ_map",
           "held_end", "frequency_for_vertices"]

_PHI = (1.0 + 5.0**0.5) / 2.0
_ICO_VERTICES = np.array(
    [
        [-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
        [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
        [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1],
    ],
    dtype=float,
)
_ICO_FACES = np.array(
    [
        [0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
        [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
        [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
        [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1],
    ]
)


def frequency_for_vertices(n_vertices: int) -> int:
    """Geodesic frequency ``m`` whose sphere has about ``n_vertices`` vertices (``10 m^2 + 2``)."""
    if n_vertices < 12:
        raise ValueError(f"need at least 12 vertices for a geodesic sphere, got {n_vertices}")
    return max(1, int(round(((n_vertices - 2) / 10.0) ** 0.5)))


def geodesic_sphere(frequency: int, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Class-I geodesic sphere: every icosahedron face split into ``frequency**2`` triangles.

    Parameters
    ----------
    frequency : int
        Subdivisions per icosahedron edge, ``m >= 1``; the sphere has ``10 m^2 + 2`` vertices
        and ``20 m^2`` faces (m = 5: 252, 9: 812, 11: 1212, 16: 2562 vertices).
    radius : float
        Sphere radius (m).

    Returns
    -------
    vertices : (10 m^2 + 2, 3) float
        Points on the sphere (m).
    faces : (20 m^2, 3) int
        Outward-oriented (counter-clockwise seen from outside) triangles.
    """
    m = int(frequency)
    if m < 1:
        raise ValueError(f"frequency must be >= 1, got {frequency}")
    # Barycentric lattice of one face: points (i, j) with i + j <= m.
    ij = [(i, j) for i in range(m + 1) for j in range(m + 1 - i)]
    index = {p: k for k, p in enumerate(ij)}
    tri = []
    for i in range(m):
        for j in range(m - i):
            tri.append((index[(i, j)], index[(i + 1, j)], index[(i, j + 1)]))
            if i + j < m - 1:
                tri.append((index[(i + 1, j)], index[(i + 1, j + 1)], index[(i, j + 1)]))
    ij = np.array(ij, dtype=float) / m
    tri = np.array(tri)
    bary = np.column_stack([1.0 - ij[:, 0] - ij[:, 1], ij[:, 0], ij[:, 1]])
    corners = _ICO_VERTICES[_ICO_FACES]  # (20, 3, 3)
    points = np.einsum("pa,fak->fpk", bary, corners).reshape(-1, 3)
    faces = (tri[None, :, :] + len(bary) * np.arange(20)[:, None, None]).reshape(-1, 3)
    # Merge the points that neighbouring icosahedron faces share (edges and corners).
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    key = np.round(points * 1e9).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    vertices = points[first] * radius
    faces = inverse.reshape(-1)[faces]
    return vertices, faces


def organ_like(frequency: int, size: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """A smooth, non-convex, kidney-like body with near-uniform, well-shaped triangles.

    The surface is the image of the unit sphere under :func:`organ_map`: an ellipsoid of
    semi-axes ``(0.5, 0.32, 0.25) * size``, bent about the z axis into a bean and indented on its
    concave side (a hilum-like dimple), so that it has regions of negative Gaussian curvature.
    A geodesic sphere is mapped onto it and its vertices are relaxed along the surface
    (:func:`_relaxed_parameters`) so that edges have similar lengths: mapped directly, the
    stretch of the map makes triangles twice as long one way as the other, which doubles the
    interpolation error of linear elements for the same vertex count.

    Parameters
    ----------
    frequency : int
        Geodesic frequency, as in :func:`geodesic_sphere` (``10 m^2 + 2`` vertices).
    size : float
        Overall length along x (m).

    Returns
    -------
    vertices : (10 m^2 + 2, 3) float
        Exactly on the smooth surface (m).
    faces : (20 m^2, 3) int
        Outward-oriented triangles.
    """
    unit, faces = _relaxed_parameters(int(frequency))
    return organ_map(unit, size), faces.copy()


def organ_like_parameters(frequency: int) -> np.ndarray:
    """Unit-sphere points whose images under :func:`organ_map` are :func:`organ_like`'s vertices.

    Returns
    -------
    (10 m^2 + 2, 3) float
        A copy (the cached array is read-only).
    """
    return _relaxed_parameters(int(frequency))[0].copy()


def held_end(vertices: np.ndarray, fraction: float = 0.25) -> np.ndarray:
    """The vertices on the ``fraction`` of the body's x extent with the smallest x: the held
    region of the test and demo bodies.

    Returns
    -------
    (n,) bool
    """
    x = np.asarray(vertices)[:, 0]
    return x < x.min() + fraction * np.ptp(x)


def organ_like_normals(frequency: int, size: float = 0.1) -> np.ndarray:
    """Exact unit outward normals of the smooth organ-like surface at :func:`organ_like`'s vertices.

    Returns
    -------
    (10 m^2 + 2, 3) float
    """
    unit, _ = _relaxed_parameters(int(frequency))
    return _map_normals(unit, _map_jacobian(unit, size))


def organ_map(points: np.ndarray, size: float = 0.1) -> np.ndarray:
    """The smooth map from the unit sphere to the organ-like body (any points, (m, 3) -> (m, 3))."""
    x, y, z = np.asarray(points, float).T
    # Dimple on the -y side, centred on the equator: makes the surface non-convex.
    dimple = 0.35 * np.exp(-((x / 0.45) ** 2 + (z / 0.55) ** 2)) * np.clip(-y, 0.0, None) ** 2
    y = y + dimple
    ex, ey, ez = 0.5 * x, 0.32 * y, 0.25 * z
    # Bend about z: the long axis curves towards -y (the concave, dimpled side).
    bend = 0.9
    radius = 1.0 / bend
    angle = ex / radius
    bx = (radius + ey) * np.sin(angle)
    by = (radius + ey) * np.cos(angle) - radius
    return np.column_stack([bx, by, ez]) * size


#: Central-difference step for the map's Jacobian (error ~ step^2 = 1e-12).
_JACOBIAN_STEP = 1e-6
#: Relaxation sweeps and step fraction: 150 sweeps bring the minimum angle from 27 to 45 degrees
#: and the manufactured-solution error at 1212 vertices from 1.6e-3 to 0.9e-3.
_RELAX_SWEEPS = 150
_RELAX_STEP = 0.8


def _map_jacobian(unit, size):
    """d organ_map / d point, (n, 3 [component], 3 [direction])."""
    h = _JACOBIAN_STEP
    return np.stack(
        [(organ_map(unit + h * e, size) - organ_map(unit - h * e, size)) / (2 * h) for e in np.eye(3)],
        axis=2,
    )


def _map_normals(unit, jacobian):
    """Normals of the mapped sphere: the cofactor of the Jacobian applied to the sphere's normal."""
    cofactor = np.linalg.det(jacobian)[:, None, None] * np.linalg.inv(jacobian).transpose(0, 2, 1)
    normal = np.einsum("nij,nj->ni", cofactor, unit)
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


@lru_cache(maxsize=16)
def _relaxed_parameters(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Sphere points whose images under :func:`organ_map` have near-uniform edge lengths.

    Each sweep moves every image vertex a step towards the mean of its neighbours, within the
    surface's tangent plane, and pulls the step back to the sphere through the map's Jacobian, so
    that the vertices stay exactly on the smooth surface.
    """
    unit, faces = geodesic_sphere(frequency)
    n = len(unit)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adjacency = sparse.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency = ((adjacency + adjacency.T) > 0).astype(float)
    degree = np.asarray(adjacency.sum(axis=1)).ravel()[:, None]
    for _ in range(_RELAX_SWEEPS):
        x = organ_map(unit, 1.0)
        jacobian = _map_jacobian(unit, 1.0)
        normal = _map_normals(unit, jacobian)
        step = adjacency @ x / degree - x
        step -= np.einsum("ni,ni->n", step, normal)[:, None] * normal
        du = np.linalg.solve(jacobian, step[..., None])[..., 0]
        du -= np.einsum("ni,ni->n", du, unit)[:, None] * unit
        unit = unit + _RELAX_STEP * du
        unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    unit.setflags(write=False)
    faces.setflags(write=False)
    return unit, faces
