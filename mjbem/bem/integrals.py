"""Compiled element integrals of the Kelvin kernels against linear shape functions.

For a collocation point ``x`` and a flat triangle with unit normal ``n`` and a quadrature rule
``(y_q, w_q)`` these add, for each corner ``a`` of the triangle,

    G[x, node_a] += A sum_q w_q phi_a(y_q) u*(x, y_q)          (mu = 1)
    H[x, vertex_a] += A sum_q w_q phi_a(y_q) p*(x, y_q; n)

into the 3 x 3 blocks of the dense BEM matrices. The kernels are those of :mod:`mjbem.bem.kelvin`
(whose NumPy versions the tests compare against); here they are fused with the quadrature sum in
compiled loops, because the far field is ``n_vertices * n_faces * 7`` kernel evaluations
(2e7 at 1200 vertices): NumPy's temporaries made that 6x slower than this.

The loops run over collocation points in parallel (each writes its own rows only).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["far_field", "pair_integrals", "displacement_pairs"]

_JIT = dict(cache=True, fastmath=False, nogil=True)


@numba.njit(inline="always", **{k: v for k, v in _JIT.items() if k != "cache"})
def _kernels(dx, dy, dz, nx, ny, nz, nu, U, T):
    """u* (mu = 1) and p* at one field point; ``U``, ``T`` are (3, 3) outputs [l, k]."""
    r = math.sqrt(dx * dx + dy * dy + dz * dz)
    inv_r = 1.0 / r
    rh0, rh1, rh2 = dx * inv_r, dy * inv_r, dz * inv_r
    drdn = rh0 * nx + rh1 * ny + rh2 * nz
    au = inv_r / (16.0 * math.pi * (1.0 - nu))
    at = -inv_r * inv_r / (8.0 * math.pi * (1.0 - nu))
    b = 1.0 - 2.0 * nu
    rh = (rh0, rh1, rh2)
    nn = (nx, ny, nz)
    for l in range(3):
        for k in range(3):
            outer = rh[l] * rh[k]
            delta = 1.0 if l == k else 0.0
            U[l, k] = au * ((3.0 - 4.0 * nu) * delta + outer)
            T[l, k] = at * (drdn * (b * delta + 3.0 * outer) - b * (rh[l] * nn[k] - rh[k] * nn[l]))


@numba.njit(parallel=True, **_JIT)
def far_field(sources, faces, corner_node, normals, points, weights, nu, skip_ptr, skip_face, H, G):
    """Add every (vertex, face) pair except the skipped ones, integrated with one rule.

    Parameters
    ----------
    sources : (c, 3) float
        Collocation points (m): row block ``i`` of ``H`` and ``G`` belongs to ``sources[i]``.
    faces : (f, 3) int
    corner_node : (f, 3) int
        Traction node of each corner (column block of ``G``).
    normals : (f, 3) float
    points : (f, q, 3) float
        Quadrature points on each face (m).
    weights : (f, q, 3) float
        ``A w_q phi_a(y_q)`` for each corner ``a`` (m^2).
    nu : float
    skip_ptr : (c + 1,) int, skip_face : (s,) int
        CSR list of the faces integrated elsewhere for each collocation point.
    H : (3 c, 3 n) float, G : (3 c, 3 m) float
        Accumulated in place.
    """
    n = sources.shape[0]
    n_faces = faces.shape[0]
    nq = points.shape[1]
    for i in numba.prange(n):
        skip = np.zeros(n_faces, dtype=np.bool_)
        for s in range(skip_ptr[i], skip_ptr[i + 1]):
            skip[skip_face[s]] = True
        U = np.empty((3, 3))
        T = np.empty((3, 3))
        sumU = np.empty((3, 3, 3))
        sumT = np.empty((3, 3, 3))
        x0, x1, x2 = sources[i, 0], sources[i, 1], sources[i, 2]
        for f in range(n_faces):
            if skip[f]:
                continue
            sumU[:] = 0.0
            sumT[:] = 0.0
            for q in range(nq):
                _kernels(
                    points[f, q, 0] - x0, points[f, q, 1] - x1, points[f, q, 2] - x2,
                    normals[f, 0], normals[f, 1], normals[f, 2], nu, U, T,
                )
                for a in range(3):
                    w = weights[f, q, a]
                    for l in range(3):
                        for k in range(3):
                            sumU[a, l, k] += w * U[l, k]
                            sumT[a, l, k] += w * T[l, k]
            for a in range(3):
                j = faces[f, a]
                m = corner_node[f, a]
                for l in range(3):
                    for k in range(3):
                        H[3 * i + l, 3 * j + k] += sumT[a, l, k]
                        G[3 * i + l, 3 * m + k] += sumU[a, l, k]


@numba.njit(**_JIT)
def pair_integrals(vertices, faces, corner_node, normals, areas, point, face, bary, weights,
                   nu, skip_first_traction, H, G):
    """Add listed (vertex, face) pairs, each integrated with the same reference rule.

    Parameters
    ----------
    point : (p,) int
        Collocation vertex of each pair.
    face : (p,) int
        Face of each pair; ``faces`` and ``corner_node`` rows are taken as given (callers rotate
        them so that a singular corner comes first).
    faces, corner_node : (p, 3) int
        Per pair: the face's vertices and traction nodes, in the rule's corner order.
    normals : (f, 3) float, areas : (f,) float
        Indexed by ``face``.
    bary : (q, 3) float, weights : (q,) float
        Reference rule in barycentric coordinates, weights summing to 1.
    skip_first_traction : bool
        Leave out the traction kernel on the first corner (the collocation point itself, whose
        diagonal block comes from the rigid-body identity).
    """
    U = np.empty((3, 3))
    T = np.empty((3, 3))
    for p in range(point.shape[0]):
        i = point[p]
        f = face[p]
        x0, x1, x2 = vertices[i, 0], vertices[i, 1], vertices[i, 2]
        va, vb, vc = faces[p, 0], faces[p, 1], faces[p, 2]
        area = areas[f]
        for q in range(bary.shape[0]):
            b0, b1, b2 = bary[q, 0], bary[q, 1], bary[q, 2]
            y0 = b0 * vertices[va, 0] + b1 * vertices[vb, 0] + b2 * vertices[vc, 0]
            y1 = b0 * vertices[va, 1] + b1 * vertices[vb, 1] + b2 * vertices[vc, 1]
            y2 = b0 * vertices[va, 2] + b1 * vertices[vb, 2] + b2 * vertices[vc, 2]
            _kernels(y0 - x0, y1 - x1, y2 - x2, normals[f, 0], normals[f, 1], normals[f, 2],
                     nu, U, T)
            for a in range(3):
                w = area * weights[q] * bary[q, a]
                j = faces[p, a]
                m = corner_node[p, a]
                for l in range(3):
                    for k in range(3):
                        G[3 * i + l, 3 * m + k] += w * U[l, k]
                        if not (skip_first_traction and a == 0):
                            H[3 * i + l, 3 * j + k] += w * T[l, k]


@numba.njit(parallel=True, **_JIT)
def displacement_pairs(sources, pair_ptr, pair_face, nodes, points, weights, nu, G):
    """Add listed (collocation point, face) pairs of the displacement kernel only, each face with
    its own points and per-corner weights (a weighted shape function: the clamp edge's,
    :mod:`mjbem.bem.clamp`).

    Parameters
    ----------
    sources : (c, 3) float
        Collocation points (m): row block ``i`` of ``G``.
    pair_ptr : (c + 1,) int, pair_face : (s,) int
        CSR list of the faces (rows of ``nodes``, ``points``, ``weights``) of each point.
    nodes : (e, 3) int
        Traction node (column block of ``G``) of each face corner.
    points : (e, q, 3) float
        Quadrature points on each face (m).
    weights : (e, q, 3) float
        Weight of each point for each corner's shape function (m^2).
    nu : float
    G : (3 c, 3 m) float
        Accumulated in place (mu = 1).
    """
    n = sources.shape[0]
    nq = points.shape[1]
    for i in numba.prange(n):
        U = np.empty((3, 3))
        T = np.empty((3, 3))
        total = np.empty((3, 3, 3))
        x0, x1, x2 = sources[i, 0], sources[i, 1], sources[i, 2]
        for s in range(pair_ptr[i], pair_ptr[i + 1]):
            e = pair_face[s]
            total[:] = 0.0
            for q in range(nq):
                _kernels(points[e, q, 0] - x0, points[e, q, 1] - x1, points[e, q, 2] - x2,
                         0.0, 0.0, 1.0, nu, U, T)
                for a in range(3):
                    w = weights[e, q, a]
                    for l in range(3):
                        for k in range(3):
                            total[a, l, k] += w * U[l, k]
            for a in range(3):
                m = nodes[e, a]
                for l in range(3):
                    for k in range(3):
                        G[3 * i + l, 3 * m + k] += total[a, l, k]
