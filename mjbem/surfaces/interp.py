"""Sparse maps between an organ's surfaces: coarse mesh -> particles -> render mesh.

Both maps are built once, at rest, as ``scipy.sparse`` CSR matrices, and applied every frame to
``(n, 3)`` arrays of displacements (or positions: both maps have rows that sum to one and
reproduce affine fields, so they map positions as they map displacements).

``barycentric_map`` (coarse vertices -> particles)
    Row ``i`` holds the three barycentric coordinates of particle ``i`` in its coarse face. The
    coarse mesh is piecewise linear, so the map reproduces every field that is linear over each
    face exactly, in particular affine fields ``u(x) = a + B x``.

``kernel_map`` (particles -> render vertices; Zhu & Gu 2012, eqs. 17-18)
    The paper moves render vertex ``i`` by the kernel-weighted mean of its neighbouring particle
    displacements, ``u_i = sum_j W(|x_i - x_j|, h) u_j / sum_j W``, with the spiky kernel
    ``W(r, h) = 15 / (pi h^6) (h - r)^3`` for ``r < h`` (the paper prints ``h < r``). Rows sum to
    one, so that mean reproduces constant fields (translations) but not rotations: on a curved
    surface the weighted centroid ``xbar_i`` of the neighbours is not the vertex itself (it lies
    inside the surface and is pulled towards denser particles), and a rotation moves ``xbar_i``
    differently from ``x_i``.

    The default ``order=1`` adds a first-order, moving-least-squares correction. With normalized
    weights ``w_j`` (sum 1), ``xbar = sum_j w_j x_j`` and ``C = sum_j w_j (x_j - xbar)(x_j - xbar)^T``,

        ``phi_j = w_j [1 + (x_j - xbar)^T C^-1 (x_i - xbar)]``,

    i.e. the paper's mean plus the neighbourhood's least-squares displacement gradient applied to
    the offset ``x_i - xbar``. Then ``sum_j phi_j = 1`` and ``sum_j phi_j x_j = x_i``: every affine
    displacement (translation, infinitesimal and finite rotation, uniform strain) is reproduced
    to round-off, and a smooth field with an error ``O(h^2 |grad^2 u|)`` that shrinks with
    particle refinement. Weights can be slightly negative (``phi`` is not a convex combination).
    ``C`` needs neighbours that are not coplanar; on a curved organ surface the curvature gives
    them depth. Where they are (numerically) coplanar, ``C`` is pseudo-inverted: affine fields are
    then reproduced in the plane of the neighbours and the render vertex's offset from that
    plane follows the plain mean (on a flat patch that offset is zero anyway).

    Every render vertex has support by construction: its radius is ``h_i = support * d_k(i)``,
    ``d_k(i)`` the distance to its ``neighbours``-th nearest eligible particle, and ``support > 1``
    puts at least ``neighbours`` particles strictly inside. With normals given, particles
    facing away from the render vertex (the other side of a thin part of the organ) are not
    eligible; a vertex left with too few eligible particles falls back to all of them.

    Bounded weights. The render vertices lie off the particle surface (the coarse mesh is a
    chordal approximation of the fine one: up to ~1 mm for the liver model), while a small
    neighbourhood on a gently curved surface has little depth in the normal direction; the
    first-order weights then grow like (offset / depth). Where a row's Lebesgue constant
    ``sum_j |phi_j|`` exceeds :data:`LEBESGUE_TARGET`, its neighbourhood is enlarged (more depth)
    until it meets the target. On the liver model (23 880 render vertices): median 1.07, 99th
    percentile 2.0, worst 2.5 with 1200 particles (rho 1); 1.28 / 2.4 / 3.6 with 3000 (rho 2.5).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from mjbem.constants import TINY

__all__ = [
    "barycentric_map",
    "kernel_map",
    "spiky_kernel",
    "BARYCENTRIC_ATOL",
    "DEFAULT_NEIGHBOURS",
    "DEFAULT_SUPPORT",
    "MAX_NEIGHBOURS",
    "LEBESGUE_TARGET",
    "NEIGHBOUR_GROWTH",
    "NORMAL_COS_MIN",
    "COVARIANCE_RCOND",
]

#: Barycentric coordinates must be >= -BARYCENTRIC_ATOL and sum to 1 within BARYCENTRIC_ATOL.
BARYCENTRIC_ATOL = 1e-9

#: Default ``k``: the radius of a render vertex is set by its k-th nearest particle.
DEFAULT_NEIGHBOURS = 6

#: Default ``support`` factor: ``h_i = support * d_k(i)``. With k = 6 and 1.3 about 10
#: particles of a uniform surface sampling fall inside ``h_i`` (nnz per row; the render map is
#: a sparse mat-vec, its cost grows with nnz: ~0.55 ms for the liver's 23 880 render vertices
#: and 1200 particles, ~0.7 ms with 3000 particles, 14 nnz per row).
DEFAULT_SUPPORT = 1.3

#: At most this many particles per render vertex (the nearest ones inside ``h_i``).
MAX_NEIGHBOURS = 64

#: Target of a row's Lebesgue constant ``sum_j |phi_j|`` (noise amplification; 1 for a convex
#: mean). First-order weights grow where the render vertex sits off the particle surface by more
#: than the neighbours' depth (the coarse mesh is a chordal approximation of the fine one, and
#: denser particles shrink the neighbourhood): there the neighbourhood is enlarged.
LEBESGUE_TARGET = 2.0

#: Neighbourhood sizes tried, as multiples of ``neighbours``, while a row misses the target.
NEIGHBOUR_GROWTH = (1.5, 2.0, 3.0, 4.0, 6.0, 8.0)

#: Render vertices processed per block (bounds the temporary arrays: ~block * 48 * 3 floats).
_BLOCK = 16384

#: A particle is eligible for a render vertex when their unit normals satisfy
#: ``n_p . n_r > NORMAL_COS_MIN`` (the same side of the surface).
NORMAL_COS_MIN = 0.0

#: Eigenvalues of the neighbourhood covariance ``C`` below ``COVARIANCE_RCOND * max eigenvalue``
#: are treated as zero (pseudo-inverse) in the first-order correction.
COVARIANCE_RCOND = 1e-9

#: Fewest eligible neighbours that define an affine fit in 3-D (4 points not coplanar).
_MIN_AFFINE = 4


def spiky_kernel(r, h):
    """Spiky SPH kernel of Zhu & Gu (2012), eq. 18 (as corrected: support ``r < h``).

    Parameters
    ----------
    r : array_like of float
        Distances (m), >= 0.
    h : array_like of float
        Support radii (m), > 0; broadcast against ``r``.

    Returns
    -------
    w : ndarray of float
        ``15 / (pi h^6) (h - r)^3`` where ``r < h``, else 0 (1/m^3).
    """
    r = np.asarray(r, dtype=float)
    h = np.asarray(h, dtype=float)
    return np.where(r < h, 15.0 / (np.pi * h**6) * np.clip(h - r, 0.0, None) ** 3, 0.0)


def _as_array(name, value, shape_tail, dtype=float):
    arr = np.asarray(value)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != tuple(shape_tail):
        want = "(n" + "".join(f", {s}" for s in shape_tail) + ")"
        raise ValueError(f"{name} must have shape {want}; got {arr.shape}")
    if dtype is float:
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise ValueError(f"{name} must be real numbers; got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.float64)
        if not np.isfinite(arr).all():
            raise ValueError(f"{name} has {int((~np.isfinite(arr)).sum())} non-finite entries")
    else:
        if not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name} must be integer indices; got dtype {arr.dtype}")
        arr = np.ascontiguousarray(arr, dtype=np.int64)
    return arr


def barycentric_map(coarse_faces, particle_faces, particle_bary, n_coarse: int) -> sp.csr_matrix:
    """Coarse-vertex -> particle interpolation matrix.

    Parameters
    ----------
    coarse_faces : (f, 3) int
        Triangles of the coarse mesh.
    particle_faces : (p,) int
        Coarse face of each particle.
    particle_bary : (p, 3) float
        Barycentric coordinates of each particle in its face (order of ``coarse_faces`` rows),
        non-negative, summing to 1.
    n_coarse : int
        Number of coarse vertices (columns).

    Returns
    -------
    B : (p, n_coarse) scipy.sparse.csr_matrix
        ``B @ u`` maps coarse vertex displacements ``u (n_coarse, 3)`` (m) to particle
        displacements ``(p, 3)`` (m). At most three nonzeros per row (explicit zeros dropped);
        rows sum to 1.

    Raises
    ------
    ValueError
        Wrong shapes, indices out of range, barycentric coordinates negative or not summing to 1.
    """
    faces = _as_array("coarse_faces", coarse_faces, (3,), dtype=int)
    pf = np.asarray(particle_faces)
    if pf.ndim != 1 or not np.issubdtype(pf.dtype, np.integer):
        raise ValueError(f"particle_faces must be a 1-D integer array; got shape {pf.shape}, dtype {pf.dtype}")
    pf = pf.astype(np.int64)
    bary = _as_array("particle_bary", particle_bary, (3,))
    n_coarse = int(n_coarse)
    if bary.shape[0] != pf.shape[0]:
        raise ValueError(f"particle_faces ({pf.shape[0]}) and particle_bary ({bary.shape[0]}) differ in length")
    if pf.size and (pf.min() < 0 or pf.max() >= faces.shape[0]):
        raise ValueError(f"particle_faces has indices outside [0, {faces.shape[0]})")
    if faces.size and (faces.min() < 0 or faces.max() >= n_coarse):
        raise ValueError(f"coarse_faces has vertex indices outside [0, {n_coarse})")
    if (bary < -BARYCENTRIC_ATOL).any() or (np.abs(bary.sum(axis=1) - 1.0) > BARYCENTRIC_ATOL).any():
        raise ValueError(
            "particle_bary must be non-negative and sum to 1 per row "
            f"(tolerance {BARYCENTRIC_ATOL:g}); worst row sum error "
            f"{np.abs(bary.sum(axis=1) - 1.0).max():.3g}, smallest entry {bary.min():.3g}"
        )
    p = pf.shape[0]
    rows = np.repeat(np.arange(p), 3)
    B = sp.csr_matrix((bary.ravel(), (rows, faces[pf].ravel())), shape=(p, n_coarse))
    B.eliminate_zeros()
    B.sort_indices()
    return B


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), TINY)


def _candidates(particles, render, count, particle_normals, render_normals):
    """The ``count`` nearest particles of every render vertex, and which of them face it.

    Returns ``idx (r, count)``, ``dist (r, count)`` sorted by distance, ``facing (r, count)``.
    """
    dist, idx = cKDTree(particles).query(render, k=count)
    dist = dist.reshape(render.shape[0], count)
    idx = idx.reshape(render.shape[0], count)
    facing = np.ones_like(dist, dtype=bool)
    if particle_normals is not None:
        facing = np.einsum("rmk,rk->rm", particle_normals[idx], render_normals) > NORMAL_COS_MIN
    return idx, dist, facing


def _level_weights(idx, dist, facing, offsets, k, support, order):
    """Weights of one neighbourhood size: the radius is ``support`` times the distance to the
    k-th nearest eligible (facing) particle; too few facing particles: all are eligible."""
    eligible = np.where((facing.sum(axis=1) >= k)[:, None], facing, True)
    kth = np.argmax(np.cumsum(eligible, axis=1) >= k, axis=1)
    d_k = dist[np.arange(dist.shape[0]), kth]
    # A vertex that coincides with k particles would get h = 0: use the nearest nonzero distance.
    positive = np.where(dist > 0.0, dist, np.inf).min(axis=1)
    h = support * np.where(d_k > 0.0, d_k, positive)
    eligible &= dist < h[:, None]
    weights = np.where(eligible, spiky_kernel(dist, h[:, None]), 0.0)
    weights /= weights.sum(axis=1, keepdims=True)
    if order == 1:
        weights = np.where(eligible, _first_order(weights, offsets), 0.0)
    return weights, eligible, h


def _first_order(weights, offsets):
    """Moving-least-squares weights from normalized kernel weights.

    Parameters
    ----------
    weights : (r, m) float
        Kernel weights normalized per row (0 outside the support).
    offsets : (r, m, 3) float
        ``x_j - x_i``: particle positions relative to the render vertex (m).

    Returns
    -------
    phi : (r, m) float
        Rows sum to 1 and ``sum_j phi_j offsets_j = 0`` (affine reproduction).
    """
    mean = np.einsum("rm,rmk->rk", weights, offsets)  # xbar - x_i
    centred = offsets - mean[:, None, :]
    cov = np.einsum("rm,rmk,rml->rkl", weights, centred, centred)
    eigval, eigvec = np.linalg.eigh(cov)
    cutoff = COVARIANCE_RCOND * eigval[:, -1:]
    inv = np.where(eigval > cutoff, 1.0 / np.where(eigval > cutoff, eigval, 1.0), 0.0)
    # g = C^+ (x_i - xbar) = -V diag(inv) V^T mean
    along = np.einsum("rlk,rl->rk", eigvec, mean)
    g = -np.einsum("rkl,rl->rk", eigvec, inv * along)
    return weights * (1.0 + np.einsum("rmk,rk->rm", centred, g))


def _kernel_rows(particles, render, particle_normals, render_normals, neighbours, support, order,
                 lebesgue_target):
    """Weights, eligibility and radii of a block of render vertices (see :func:`kernel_map`)."""
    count = min(MAX_NEIGHBOURS, particles.shape[0])
    idx, dist, facing = _candidates(particles, render, count, particle_normals, render_normals)
    offsets = particles[idx] - render[:, None, :] if order == 1 else None
    levels = [neighbours]
    if order == 1 and lebesgue_target is not None:
        levels += sorted({min(count, int(round(neighbours * g))) for g in NEIGHBOUR_GROWTH} - {neighbours})
    best_w = best_e = best_h = best_l = None
    todo = np.arange(render.shape[0])
    for k in levels:
        sub = (idx[todo], dist[todo], facing[todo], None if offsets is None else offsets[todo])
        w, e, h = _level_weights(*sub, k, support, order)
        leb = np.abs(w).sum(axis=1)
        if best_w is None:
            best_w, best_e, best_h, best_l = w, e, h, leb
        else:
            better = leb < best_l[todo]
            rows = todo[better]
            best_w[rows], best_e[rows], best_h[rows], best_l[rows] = w[better], e[better], h[better], leb[better]
        if lebesgue_target is None:
            break
        todo = todo[best_l[todo] > lebesgue_target]
        if todo.size == 0:
            break
    return idx, best_w, best_e, best_h


def kernel_map(
    particle_rest,
    render_rest,
    *,
    neighbours: int = DEFAULT_NEIGHBOURS,
    support: float = DEFAULT_SUPPORT,
    order: int = 1,
    particle_normals=None,
    render_normals=None,
    lebesgue_target: float | None = LEBESGUE_TARGET,
    return_radius: bool = False,
):
    """Particle -> render-vertex interpolation matrix with the spiky kernel (eqs. 17-18).

    Parameters
    ----------
    particle_rest : (p, 3) float
        Particle positions at rest (m).
    render_rest : (r, 3) float
        Render (fine) mesh vertex positions at rest (m).
    neighbours : int
        ``k``: the support radius of vertex ``i`` is ``h_i = support * d_k(i)`` with ``d_k(i)`` the
        distance to its k-th nearest eligible particle. ``order=1`` needs ``k >= 4``.
    support : float
        Radius factor, > 1, so that at least ``k`` particles have a positive weight.
    order : {0, 1}
        0: the paper's normalized kernel mean (reproduces constant displacements only).
        1 (default): plus the first-order moving-least-squares correction of the module notes
        (reproduces affine displacements, hence rigid motions, to round-off).
    particle_normals, render_normals : (p, 3) and (r, 3) float, optional
        Unit outward normals; when both are given, particles facing away from a render vertex
        are left out of its neighbourhood (see :data:`NORMAL_COS_MIN`).
    lebesgue_target : float or None
        ``order=1`` only: where a row's Lebesgue constant ``sum_j |phi_j|`` (its worst-case
        amplification of particle noise; 1 for a convex mean) exceeds this, the neighbourhood
        grows (``k`` times :data:`NEIGHBOUR_GROWTH`) and the smallest one reaching the target,
        or else the one with the smallest constant, is kept. ``None``: fixed ``k``.
    return_radius : bool
        Also return the support radius of each render vertex.

    Returns
    -------
    W : (r, p) scipy.sparse.csr_matrix
        ``W @ u_particles (p, 3)`` gives render displacements ``(r, 3)`` (m). Rows sum to 1;
        every row has at least ``k`` nonzeros, at most :data:`MAX_NEIGHBOURS`.
    h : (r,) float
        Support radii (m), only with ``return_radius=True``.

    Raises
    ------
    ValueError
        Bad shapes or non-finite input, fewer particles than ``neighbours``, ``support <= 1``,
        ``order`` not 0 or 1.
    """
    particles = _as_array("particle_rest", particle_rest, (3,))
    render = _as_array("render_rest", render_rest, (3,))
    neighbours = int(neighbours)
    if order not in (0, 1):
        raise ValueError(f"order must be 0 (kernel mean) or 1 (first-order corrected); got {order!r}")
    minimum = _MIN_AFFINE if order == 1 else 1
    if not minimum <= neighbours <= MAX_NEIGHBOURS:
        raise ValueError(f"neighbours must be in [{minimum}, {MAX_NEIGHBOURS}] for order={order}; got {neighbours}")
    if particles.shape[0] < neighbours:
        raise ValueError(f"need at least neighbours={neighbours} particles; got {particles.shape[0]}")
    if not (np.isfinite(support) and support > 1.0):
        raise ValueError(f"support must be a finite factor > 1 (h = support * d_k); got {support!r}")
    if lebesgue_target is not None and not (np.isfinite(lebesgue_target) and lebesgue_target >= 1.0):
        raise ValueError(f"lebesgue_target must be >= 1 (or None); got {lebesgue_target!r}")
    if (particle_normals is None) != (render_normals is None):
        raise ValueError("give both particle_normals and render_normals, or neither")
    if particle_normals is not None:
        particle_normals = _unit(_as_array("particle_normals", particle_normals, (3,)))
        render_normals = _unit(_as_array("render_normals", render_normals, (3,)))
        if particle_normals.shape[0] != particles.shape[0] or render_normals.shape[0] != render.shape[0]:
            raise ValueError("normals must have one row per particle / render vertex")

    rows, cols, vals, radii = [], [], [], []
    for start in range(0, render.shape[0], _BLOCK):
        block = slice(start, start + _BLOCK)
        idx, w, e, h = _kernel_rows(particles, render[block], particle_normals,
                                    None if render_normals is None else render_normals[block],
                                    neighbours, support, order, lebesgue_target)
        r, c = np.nonzero(e)
        rows.append(r + start)
        cols.append(idx[r, c])
        vals.append(w[r, c])
        radii.append(h)
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(render.shape[0], particles.shape[0]))
    W.sort_indices()
    return (W, np.concatenate(radii)) if return_radius else W
