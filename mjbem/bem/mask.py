"""The pressure mask: spread a force on one vertex over its neighbourhood (paper eq. 13).

A contact force lands on one vertex of the coarse BEM mesh; applied there as a point load it
would give a singular, mesh-dependent dent. The mask spreads it over the vertex's topological
neighbourhood, found breadth-first over the mesh edges, with Gaussian weights

    w_ij = exp(-(r_ij / width_j)**2) / sum_i exp(-(r_ij / width_j)**2),

where ``r_ij`` is the Euclidean distance (m) from the loaded vertex ``j`` to the neighbour ``i``
and ``width_j = support_j / SUPPORT_WIDTHS`` with ``support_j`` the support radius of ``j``'s
neighbourhood: the given ``radius``, or the distance to its farthest member for ``depth`` and
``scale``. With ``SUPPORT_WIDTHS = 2`` the weight at the edge of the support is
``exp(-4) ~ 0.018`` of the centre's, so the truncation is gentle. The weights of each loaded
vertex sum to one: the total force is conserved exactly (to round-off).

Eq. 13 as printed, ``exp(-r^2) / (pi^1.5 h^3)``, is not scale-free (r in metres makes it almost
constant); the width above scales with the neighbourhood (see ``DESIGN.md``).

The neighbourhood is chosen by exactly one of

- ``depth=h``: the vertices within ``h`` edge rings (``h = 0``: the vertex alone, identity);
- ``radius=R``: vertices within ``R`` metres reached through vertices within ``R`` (the patch
  stays connected on the surface, so it does not jump across a thin gap or fold);
- ``scale=s``: the paper's "mask scale", neighbours / total vertices (0.01-0.05): the
  ``m = max(1, round(s n))`` first vertices in breadth-first order (whole rings, the last ring
  truncated to its nearest vertices).

Excluded vertices (e.g. held ones) receive nothing: they are left out of every neighbourhood
(``scale`` then counts only eligible vertices) and the weights are renormalized. A vertex whose
whole neighbourhood is excluded (a load on the held region) passes its force to the eligible
vertices of the nearest ring that has any, so the total is still conserved; drop loads on held
vertices before spreading if the support should absorb them instead.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from mjbem import checks
from mjbem.constants import DEFAULT_MASK_SCALE
from mjbem.surfaces.meshcheck import as_points

__all__ = ["PressureMask", "vertex_adjacency", "SUPPORT_WIDTHS", "DEFAULT_SCALE"]

#: The support radius of a neighbourhood spans this many Gaussian widths.
SUPPORT_WIDTHS = 2.0

#: Mask scale used when none of ``depth``, ``radius``, ``scale`` is given (paper: 0.01-0.05):
#: :data:`mjbem.constants.DEFAULT_MASK_SCALE`.
DEFAULT_SCALE = DEFAULT_MASK_SCALE


def vertex_adjacency(faces, n: int) -> sp.csr_matrix:
    """Vertex-vertex adjacency of a triangle mesh.

    Parameters
    ----------
    faces : (f, 3) int
        Triangles, indices in ``[0, n)``.
    n : int
        Number of vertices.

    Returns
    -------
    adjacency : (n, n) scipy.sparse.csr_matrix of int8
        Symmetric, 1 where two vertices share an edge, 0 on the diagonal; sorted indices.
    """
    faces = np.asarray(faces, dtype=np.int64)
    i = faces.ravel()
    j = faces[:, [1, 2, 0]].ravel()
    rows, cols = np.r_[i, j], np.r_[j, i]
    keep = rows != cols
    adj = sp.csr_matrix(
        (np.ones(int(keep.sum()), dtype=np.int8), (rows[keep], cols[keep])), shape=(n, n)
    )
    adj.data[:] = 1  # duplicates were summed
    adj.sort_indices()
    return adj


def _faces(faces, n: int) -> np.ndarray:
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (f, 3); got {arr.dtype} {arr.shape}")
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise ValueError(f"faces index vertices outside [0, {n}): min {arr.min()}, max {arr.max()}")
    return arr.astype(np.int64)


def _exclude_mask(exclude, n: int) -> np.ndarray:
    if exclude is None:
        return np.zeros(n, dtype=bool)
    arr = np.asarray(exclude)
    if arr.dtype == np.bool_:
        if arr.shape != (n,):
            raise ValueError(f"exclude as a boolean mask must have shape ({n},); got {arr.shape}")
        mask = arr.copy()
    elif arr.size == 0 or (arr.ndim == 1 and np.issubdtype(arr.dtype, np.integer)):
        idx = arr.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ValueError(f"exclude indices must be in [0, {n}); got min {idx.min()}, max {idx.max()}")
        mask = np.zeros(n, dtype=bool)
        mask[idx] = True
    else:
        raise ValueError(f"exclude must be a bool mask ({n},) or 1-D int indices; got {arr.dtype} {arr.shape}")
    if mask.all():
        raise ValueError(f"exclude covers all {n} vertices: no vertex could receive force")
    return mask


def _bfs(step, vertices, sources, eligible, *, max_ring, radius, target):
    """Breadth-first rings from every source at once.

    Parameters
    ----------
    step : (n, n) csr float32
        Adjacency plus identity (pattern).
    vertices : (n, 3) float
    sources : (k,) int
    eligible : (n,) bool
        Vertices that count towards ``target`` and are returned.
    max_ring : int or None
        Last ring to add.
    radius : float or None
        Vertices farther than this from their source are neither kept nor walked through.
    target : int or None
        A source stops once it has this many eligible vertices.

    Returns
    -------
    row, col : (e,) int
        Entry ``e``: vertex ``col`` belongs to the neighbourhood of ``sources[row]``.
    ring : (e,) int
    dist : (e,) float
        Distance from the source (m).
    """
    n = vertices.shape[0]
    k = sources.size
    active = np.arange(k)
    reach = sp.csr_matrix((np.ones(k, dtype=np.float32), (active, sources)), shape=(k, n))
    rows, cols, rings, dists = [active], [sources], [np.zeros(k, np.int64)], [np.zeros(k)]
    count = eligible[sources].astype(np.int64)
    ring = 0
    while active.size:
        done = np.zeros(active.size, dtype=bool)
        if target is not None:
            done |= count[active] >= target
        if max_ring is not None and ring >= max_ring:
            done[:] = True
        reach, active = reach[~done], active[~done]
        if not active.size:
            break
        ring += 1
        grown = reach @ step
        grown.data[:] = 1.0
        new = (grown - reach).tocoo()
        new_mask = new.data > 0
        r, c = new.row[new_mask], new.col[new_mask]
        d = np.linalg.norm(vertices[c] - vertices[sources[active[r]]], axis=1)
        if radius is not None:
            inside = d <= radius
            r, c, d = r[inside], c[inside], d[inside]
        exhausted = np.bincount(r, minlength=active.size) == 0
        rows.append(active[r]), cols.append(c), rings.append(np.full(r.size, ring)), dists.append(d)
        count += np.bincount(active[r], weights=eligible[c], minlength=k).astype(np.int64)
        reach = reach + sp.csr_matrix((np.ones(r.size, np.float32), (r, c)), shape=reach.shape)
        reach, active = reach[~exhausted], active[~exhausted]
    row, col = np.concatenate(rows), np.concatenate(cols)
    ring, dist = np.concatenate(rings), np.concatenate(dists)
    keep = eligible[col]
    return row[keep], col[keep], ring[keep], dist[keep]


class PressureMask:
    """Force-conserving Gaussian spreading of vertex forces over topological neighbourhoods.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions (m).
    faces : (f, 3) int
        Triangles (only their edges are used).
    depth : int, optional
        Neighbourhood = vertices within ``depth`` edge rings.
    radius : float, optional
        Neighbourhood = vertices within ``radius`` metres, connected through such vertices.
    scale : float, optional
        Mask scale in (0, 1]: neighbourhood = the ``max(1, round(scale * n))`` first vertices
        in breadth-first order. Default :data:`DEFAULT_SCALE` if none of the three is given.
    exclude : (n,) bool or (k,) int, optional
        Vertices that receive no force (e.g. held vertices).

    Attributes
    ----------
    matrix : (n, n) scipy.sparse.csc_matrix
        The spreading operator ``S``: column ``j`` holds the weights (summing to 1) that spread
        a force on vertex ``j``; ``spread_dense(F) == S @ F``.
    sizes : (n,) int
        Neighbourhood size of every vertex.
    support : (n,) float
        Support radius of every vertex's neighbourhood (m); Gaussian width is
        ``support / SUPPORT_WIDTHS``.
    """

    def __init__(self, vertices, faces, *, depth=None, radius=None, scale=None, exclude=None):
        vertices = as_points("vertices", vertices)
        n = vertices.shape[0]
        faces = _faces(faces, n)
        given = [name for name, v in (("depth", depth), ("radius", radius), ("scale", scale)) if v is not None]
        if len(given) > 1:
            raise ValueError(f"give one of depth, radius, scale; got {', '.join(given)}")
        if not given:
            scale = DEFAULT_SCALE
        max_ring = radius_m = target = None
        if depth is not None:
            if int(depth) != depth or depth < 0:
                raise ValueError(f"depth must be an integer >= 0 (edge rings); got {depth!r}")
            max_ring = int(depth)
        elif radius is not None:
            radius_m = checks.positive("radius", radius, "m")
        else:
            scale = float(scale)
            if not (0.0 < scale <= 1.0):
                raise ValueError(f"scale (neighbours / total vertices) must be in (0, 1]; got {scale!r}")
            target = max(1, int(round(scale * n)))
        self.n = n
        self.exclude = _exclude_mask(exclude, n)
        self.adjacency = vertex_adjacency(faces, n)
        eligible = ~self.exclude

        step = (self.adjacency + sp.identity(n, dtype=np.int8, format="csr")).astype(np.float32).tocsr()
        sources = np.arange(n)
        row, col, ring, dist = _bfs(
            step, vertices, sources, eligible, max_ring=max_ring, radius=radius_m, target=target
        )
        if target is not None:
            # Whole rings, the last one truncated to its nearest vertices: rank by (ring, distance).
            order = np.lexsort((dist, ring, row))
            row, col, ring, dist = row[order], col[order], ring[order], dist[order]
            start = np.searchsorted(row, np.arange(n))
            keep = np.arange(row.size) - start[row] < target
            row, col, dist = row[keep], col[keep], dist[keep]
        # Loads whose neighbourhood is entirely excluded go to the nearest eligible ring.
        empty = np.flatnonzero(np.bincount(row, minlength=n) == 0)
        if empty.size:
            r2, c2, _, d2 = _bfs(step, vertices, empty, eligible, max_ring=None, radius=None, target=1)
            row, col, dist = np.r_[row, empty[r2]], np.r_[col, c2], np.r_[dist, d2]

        support = np.zeros(n)
        np.maximum.at(support, row, dist)
        if radius_m is not None:
            fell_back = np.zeros(n, dtype=bool)
            fell_back[empty] = True
            support[~fell_back] = radius_m
        width = support / SUPPORT_WIDTHS
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(width[row] > 0, dist / width[row], 0.0)
        w = np.exp(-(z**2))
        total = np.bincount(row, weights=w, minlength=n)
        w = w / total[row]
        # Row j of M is the neighbourhood of j: M is the CSR form of S^T, i.e. S in CSC.
        m = sp.csr_matrix((w, (row, col)), shape=(n, n))
        m.sort_indices()
        self._indptr = m.indptr.astype(np.int64)
        self._indices = m.indices.astype(np.int64)
        self._weights = m.data
        self.matrix = sp.csc_matrix((m.data, m.indices, m.indptr), shape=(n, n))
        self._dense = self.matrix.tocsr()
        self.sizes = np.diff(self._indptr)
        self.support = support
        # Per-vertex views of the columns of S, as Python lists: the runtime spread gathers a
        # few of them without building index arrays.
        ptr = self._indptr.tolist()
        self._cols = [self._indices[a:b] for a, b in zip(ptr[:-1], ptr[1:])]
        self._wcol = [self._weights[a:b] for a, b in zip(ptr[:-1], ptr[1:])]
        self._len = self.sizes.tolist()
        # Scratch for spread(); makes an instance unsafe to share between threads.
        self._flag = np.zeros(n, dtype=bool)
        self._slot = np.zeros(n, dtype=np.int64)

    @property
    def mask_scale(self) -> float:
        """Mean neighbourhood size over the number of vertices (the paper's mask scale)."""
        return float(self.sizes.mean() / self.n)

    def neighbourhood(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(m,)`` and weights ``(m,)`` (summing to 1) that spread a force on vertex ``j``."""
        a, b = self._indptr[j], self._indptr[j + 1]
        return self._indices[a:b].copy(), self._weights[a:b].copy()

    def spread(self, indices, forces) -> tuple[np.ndarray, np.ndarray]:
        """Spread forces on a few vertices over their neighbourhoods (runs every step).

        Parameters
        ----------
        indices : (k,) int
            Loaded vertices (repeats allowed: their forces add).
        forces : (k, 3) float
            Force on each (N).

        Returns
        -------
        indices : (m,) int64
            Sorted union of the neighbourhoods.
        forces : (m, 3) float64
            Masked forces (N); they sum to ``forces.sum(axis=0)``.

        Notes
        -----
        Uses scratch arrays held by the instance: do not call it on one instance from several
        threads at once.
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        f = np.asarray(forces, dtype=np.float64).reshape(-1, 3)
        if idx.size != f.shape[0]:
            raise ValueError(f"indices ({idx.size},) and forces {f.shape} disagree")
        if idx.size == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        if idx.min() < 0 or idx.max() >= self.n:
            raise ValueError(f"indices must be in [0, {self.n}); got min {idx.min()}, max {idx.max()}")
        if idx.size == 1:
            j = int(idx[0])
            return self._cols[j].copy(), self._wcol[j][:, None] * f
        il = idx.tolist()
        cols = np.concatenate([self._cols[j] for j in il])
        fw = np.repeat(f, [self._len[j] for j in il], axis=0)
        fw *= np.concatenate([self._wcol[j] for j in il])[:, None]
        # Union of the neighbourhoods through persistent scratch arrays (O(n) flag scan, no sort).
        flag, slot = self._flag, self._slot
        flag[cols] = True
        touched = np.flatnonzero(flag)
        flag[touched] = False
        slot[touched] = np.arange(touched.size)
        inv = slot[cols]
        out = np.empty((touched.size, 3))
        for d in range(3):
            out[:, d] = np.bincount(inv, weights=fw[:, d], minlength=touched.size)
        return touched, out

    def spread_dense(self, forces) -> np.ndarray:
        """Spread a full force field: ``(n, 3)`` forces (N) -> ``(n, 3)`` masked forces (N)."""
        f = as_points("forces", forces)
        if f.shape[0] != self.n:
            raise ValueError(f"forces must have shape ({self.n}, 3); got {f.shape}")
        return self._dense @ f
