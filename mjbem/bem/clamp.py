"""The clamp edge: the held region's reaction, singular as ``r^(-1/2)`` at the region's boundary.

Where a held (clamped) part of an elastic body's surface meets the free part, the reaction
traction on the held side grows as ``r^(-1/2)`` with the distance ``r`` from the boundary curve
(the mixed Dirichlet-Neumann singularity of a smooth surface, as at a crack front). Linear
traction on the held faces along the boundary cannot carry it. The error this makes is not local:
the free part turns about the boundary, and a displacement far from it depends on where the
clamp effectively ends. On the kidney's conforming mesh at 1191 vertices (issue 12) the linear
BEM was 4.1 % off the FEM and behaved as if its held region were about 0.2 mm larger than it is
(edges of 3.2 mm). Holding 0.5 mm more moves the displacement by 7 %.

Representation
    On every held face with one edge ``(a, b)`` on the held region's boundary (a held face on one
    side of that edge, a free face on the other) and its third corner ``c``, the traction is

        ``t(y) = (t_a phi_a(y) + t_b phi_b(y) + t_c phi_c(y)) / sqrt(phi_c(y))``

    with ``phi_c`` proportional to the distance from the edge, so ``t ~ r^(-1/2)`` there. The
    nodal values stay the unknowns: at ``c`` the traction is ``t_c``, and along the edge the
    ``t_a``, ``t_b`` are the coefficients of the singular term. Every other face keeps linear
    traction, and the free side's displacement (``~ r^(1/2)``) is left linear. Tried on the kidney,
    the singular displacement moved the error by 0.1 point where the traction moved it by 1.8.

    What it gives (kidney, conforming meshes, nu = 0.3, against the organ FEM at level 2): 5.55 /
    4.08 / 2.79 % at 611 / 1191 / 2459 vertices without it, 3.56 / 2.30 / 1.35 % with it. The rate
    goes from h^1.0 to h^1.4. The vertex-held plain mesh of the same sizes gives 3.78 / 2.65 / 1.84 %.

    Only a boundary the mesh follows gets it (the ``held_edge="singular"`` treatment of
    :mod:`mjbem.bem.operator`, the default on a smooth held edge). On a vertex mask's staircase
    the faces along the boundary do not lie along the true edge. A smooth traction is not exact
    in this basis: a manufactured solution without the singularity converges at first order on
    the faces along the edge (``held_edge="split"`` keeps the linear basis).

Integration
    ``G``'s columns of those corners get the difference from the linear basis,
    ``int u*(x_i, y) phi_j(y) (phi_c(y)^(-1/2) - 1) dA``, added to the ordinary assembly. The map
    ``phi_c = sigma^2``, ``y = (1 - sigma^2)((1 - t) a + t b) + sigma^2 c`` has
    ``dA = 4 A sigma (1 - sigma^2) dsigma dt``, so the weight becomes
    ``4 A (1 - sigma)(1 - sigma^2) phi_j``. That is a polynomial, and tensor Gauss rules integrate
    it. Collocation points at least :data:`NEAR_DIAMETERS` face diameters away get
    :data:`ORDER_FAR` squared points. Nearer ones, the face's own corners included, where
    ``u* ~ 1/r``, get a composite rule graded geometrically towards ``sigma = 0`` and ``t = 0, 1``
    (the edge and its ends).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from mjbem.bem import integrals

__all__ = ["edge_faces", "add_singular_traction", "VERSION", "NEAR_DIAMETERS", "ORDER_FAR"]

#: Bumped whenever the representation or its integration changes (in operator cache keys).
VERSION = 1
#: Collocation points nearer than this many face diameters (from the face's centroid, plus its
#: circumradius) get the graded composite rule.
NEAR_DIAMETERS = 3.0
#: Gauss points per direction of the far rule (the weight is of degree 4 in sigma; at three
#: diameters the kernel's variation over the face is then integrated to ~1e-7 relative).
ORDER_FAR = 6
#: Gauss points per interval and geometric levels of the near rule.
ORDER_NEAR = 6
LEVELS_NEAR = 4
#: Gauss points per direction of the rule for a collocation point at an end of the edge.
ORDER_CORNER = 10


def edge_faces(faces, fixed) -> np.ndarray:
    """Held faces with one edge on the held region's boundary, corners ordered ``(a, b, c)``.

    Parameters
    ----------
    faces : (f, 3) int
        Outward triangles.
    fixed : (n,) bool
        Held vertices.

    Returns
    -------
    (k, 3) int
        ``a, b``: the boundary edge's vertices, ``c``: the third corner, in the face's own
        (cyclic) order. A held face is one whose three vertices are held, and a boundary edge one
        that a held face shares with a face that is not held. Faces with two or three boundary
        edges (a corner or a sliver of the region) are left out.
    """
    faces = np.asarray(faces, dtype=np.int64)
    fixed = np.asarray(fixed, dtype=bool)
    held = fixed[faces].all(axis=1)
    n = len(fixed)
    free_edges = np.concatenate([faces[~held][:, [a, (a + 1) % 3]] for a in range(3)])
    free_codes = np.sort(free_edges[:, 0] * n + free_edges[:, 1])
    held_faces = faces[held]
    # corner a's opposite edge (a+1, a+2) is a boundary edge when its twin (a+2, a+1) is free
    twin = np.stack([held_faces[:, (a + 2) % 3] * n + held_faces[:, (a + 1) % 3] for a in range(3)],
                    axis=1)
    pos = np.clip(np.searchsorted(free_codes, twin), 0, max(len(free_codes) - 1, 0))
    on_boundary = (free_codes[pos] == twin) if len(free_codes) else np.zeros_like(twin, bool)
    one = on_boundary.sum(axis=1) == 1
    c = np.argmax(on_boundary[one], axis=1)        # the corner opposite the boundary edge
    order = (c[:, None] + np.array([1, 2, 0])) % 3
    return np.take_along_axis(held_faces[one], order, axis=1)


def _composite(edges, order):
    x, w = np.polynomial.legendre.leggauss(order)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    lo, hi = np.asarray(edges[:-1]), np.asarray(edges[1:])
    return ((lo[:, None] + (hi - lo)[:, None] * x).ravel(), ((hi - lo)[:, None] * w).ravel())


@lru_cache(maxsize=None)
def _rule(near: bool):
    """``(sigma, t, weight)`` of the far or the near tensor rule on the unit square."""
    if near:
        toward_zero = np.concatenate([[0.0], 0.5 ** np.arange(LEVELS_NEAR, 0, -1), [1.0]])
        sigma = _composite(toward_zero, ORDER_NEAR)
        half = 0.5 * toward_zero[:-1]
        t = _composite(np.concatenate([half, 1.0 - half[::-1]]), ORDER_NEAR)
    else:
        sigma = t = _composite([0.0, 1.0], ORDER_FAR)
    S, T = np.meshgrid(sigma[0], t[0], indexing="ij")
    W = np.outer(sigma[1], t[1])
    return S.ravel(), T.ravel(), W.ravel()


def _face_rule(corners, near: bool):
    """Points ``(k, q, 3)`` and per-corner weights ``(k, q, 3)`` of the difference integral."""
    S, T, W = _rule(near)
    s = S ** 2
    phi = np.stack([(1.0 - s) * (1.0 - T), (1.0 - s) * T, s], axis=1)         # (q, 3)
    return _points_weights(corners, phi, 4.0 * (1.0 - S) * (1.0 - s) * W)


@lru_cache(maxsize=None)
def _corner_rule():
    """``(phi (q, 3), weight (q,))`` of the rule for a collocation point at corner ``a``.

    Duffy's map from ``a``, ``y = (1 - u) a + u (1 - v) b + u v c`` (``phi_c = u v``,
    ``dA = 2 A u du dv``), then ``u = p^2``, ``v = q^2``: the weight times ``u*``'s ``1 / r``
    becomes ``8 A p^2 (1 - p q) phi_j / r``, with ``r ~ p^2``: smooth in ``(p, q)``."""
    x, w = _composite([0.0, 1.0], ORDER_CORNER)
    P, Q = np.meshgrid(x, x, indexing="ij")
    P, Q, W = P.ravel(), Q.ravel(), np.outer(w, w).ravel()
    u, v = P ** 2, Q ** 2
    phi = np.stack([1.0 - u, u * (1.0 - v), u * v], axis=1)
    return phi, 8.0 * P ** 2 * (1.0 - P * Q) * W


def _points_weights(corners, phi, scale):
    """Points ``y = sum_j phi_j x_j`` and weights ``A scale phi_j`` on every face."""
    points = np.einsum("qa,kad->kqd", phi, corners)
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    weights = area[:, None, None] * (scale[:, None] * phi)[None]
    return np.ascontiguousarray(points), np.ascontiguousarray(weights)


def _csr(point, face, n):
    order = np.lexsort((face, point))
    return (np.searchsorted(point[order], np.arange(n + 1)).astype(np.int64),
            np.ascontiguousarray(face[order], dtype=np.int64))


def add_singular_traction(vertices, corners, nu, G) -> None:
    """Add the singular traction's difference integrals to ``G`` (module docstring).

    Parameters
    ----------
    vertices : (n, 3) float
        Surface vertices (m), the collocation points.
    corners : (k, 3) int
        :func:`edge_faces`; on held faces every corner's traction node is its vertex.
    nu : float
        Poisson ratio.
    G : (3 n, 3 m) float
        Displacement-kernel matrix for ``mu = 1`` (m), accumulated in place.
    """
    vertices = np.asarray(vertices, dtype=float)
    corners = np.asarray(corners, dtype=np.int64)
    k, n = len(corners), len(vertices)
    if k == 0:
        return
    tri = vertices[corners]
    centroid = tri.mean(axis=1)
    diameter = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(axis=1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
    near = np.zeros((n, k), dtype=bool)
    for e, points in enumerate(cKDTree(vertices).query_ball_point(centroid, NEAR_DIAMETERS * diameter + radius)):
        near[points, e] = True
    # the edge's own ends (a point at a or b of face e) get the corner rule, from that end
    at_a, at_b = np.zeros((n, k), dtype=bool), np.zeros((n, k), dtype=bool)
    at_a[corners[:, 0], np.arange(k)] = True
    at_b[corners[:, 1], np.arange(k)] = True
    near &= ~(at_a | at_b)
    far = ~(near | at_a | at_b)
    corner_phi, corner_scale = _corner_rule()
    from_b = [1, 0, 2]                                # b first: the same rule from b
    for pairs, order, (y, w) in (
            (far, slice(None), _face_rule(tri, False)),
            (near, slice(None), _face_rule(tri, True)),
            (at_a, slice(None), _points_weights(tri, corner_phi, corner_scale)),
            (at_b, from_b, _points_weights(tri[:, from_b], corner_phi, corner_scale))):
        point, face = np.nonzero(pairs)
        if not len(point):
            continue
        ptr, pair_face = _csr(point, face, n)
        integrals.displacement_pairs(vertices, ptr, pair_face, np.ascontiguousarray(corners[:, order]),
                                     y, w, float(nu), G)
