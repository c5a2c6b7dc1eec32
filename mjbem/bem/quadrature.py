"""Quadrature rules on triangles: regular (Dunavant), subdivided (near pairs), Duffy (singular).

Every rule is given in barycentric coordinates with weights normalised so that, for a flat
triangle of area ``A``, ``integral f dA ~= A * sum_q w_q f(y_q)`` (the weights sum to 1).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["dunavant7", "subdivided", "duffy", "rotate_to_corner"]


@lru_cache(maxsize=None)
def dunavant7() -> tuple[np.ndarray, np.ndarray]:
    """The 7-point rule of degree 5 (Dunavant 1985; the paper's 7-point Gauss rule).

    Returns
    -------
    points : (7, 3) float
        Barycentric coordinates.
    weights : (7,) float
        Sum to 1.
    """
    a1, b1 = 0.059715871789770, 0.470142064105115
    a2, b2 = 0.797426985353087, 0.101286507323456
    points = np.array(
        [
            [1 / 3, 1 / 3, 1 / 3],
            [a1, b1, b1], [b1, a1, b1], [b1, b1, a1],
            [a2, b2, b2], [b2, a2, b2], [b2, b2, a2],
        ]
    )
    weights = np.array([0.225] + [0.132394152788506] * 3 + [0.125939180544827] * 3)
    return _frozen(points), _frozen(weights)


@lru_cache(maxsize=None)
def subdivided(level: int) -> tuple[np.ndarray, np.ndarray]:
    """The 7-point rule on each of the ``4**level`` triangles of a uniform midpoint subdivision.

    Returns
    -------
    points : (7 * 4**level, 3) float
        Barycentric coordinates in the parent triangle.
    weights : (7 * 4**level,) float
        Sum to 1.
    """
    corners = np.eye(3)[None]  # (1, 3, 3): sub-triangles' corners in parent barycentrics
    for _ in range(level):
        a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        corners = np.concatenate(
            [np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]
        )
    base_points, base_weights = dunavant7()
    points = np.einsum("qa,sak->sqk", base_points, corners).reshape(-1, 3)
    weights = np.tile(base_weights / len(corners), len(corners))
    return _frozen(points), _frozen(weights)


@lru_cache(maxsize=None)
def duffy(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Duffy rule for an integrand singular like ``1/r`` at the triangle's first corner.

    The triangle is the image of the unit square under ``(u, v) -> corner0 + u (e1 + v (e2 - e1))``,
    whose Jacobian ``2 A u`` cancels the ``1/r`` singularity; Gauss-Legendre of ``order`` points in
    ``u`` and ``v`` then integrates a smooth function.

    Returns
    -------
    points : (order**2, 3) float
        Barycentric coordinates, singular corner first.
    weights : (order**2,) float
        Sum to 1.
    """
    x, w = np.polynomial.legendre.leggauss(order)
    x, w = (x + 1) / 2, w / 2
    u, v = np.meshgrid(x, x, indexing="ij")
    wu, wv = np.meshgrid(w, w, indexing="ij")
    points = np.column_stack([1 - u.ravel(), (u * (1 - v)).ravel(), (u * v).ravel()])
    weights = (2 * u * wu * wv).ravel()
    return _frozen(points), _frozen(weights)


def rotate_to_corner(faces: np.ndarray, corner: np.ndarray) -> np.ndarray:
    """Faces with their vertices cyclically rotated so that local ``corner`` comes first.

    Parameters
    ----------
    faces : (m, 3) int
    corner : (m,) int in {0, 1, 2}

    Returns
    -------
    (m, 3) int
        Same orientation, ``faces[i, corner[i]]`` in column 0.
    """
    order = (np.asarray(corner)[:, None] + np.arange(3)[None, :]) % 3
    return np.take_along_axis(faces, order, axis=1)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.setflags(write=False)
    return a
