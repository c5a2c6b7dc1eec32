"""An organ's load: where forces land on the coarse mesh, the nodal-load bookkeeping, and the
particle targets the load gives (Zhu & Gu 2012, section 3.2).

:func:`check_forces`, :func:`check_indices`, :func:`check_barycentric` and
:func:`project_points` check and place the forces given to
:meth:`mjbem.organ.organ.Organ.apply_forces`. :class:`NodalLoad` holds the nodal forces on the
coarse vertices (before the pressure mask) and which vertices were written since the last
clear, so that clearing and reading cost what was touched, not the mesh. :class:`TargetMap` turns the load on the free vertices into particle
targets: through the mask and the compliance (the compliance with the mask folded in, when it
can be), then the barycentric map restricted to the free vertices, ``x_t = x_rest + B_free u``.
When that operator is a float32 :class:`mjbem.bem.operator.Compliance`, both products run in
one compiled pass (:func:`targets_kernel`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["NodalLoad", "TargetMap", "targets_kernel", "NO_LOAD", "BARYCENTRIC_TOLERANCE",
           "check_forces", "check_indices", "check_barycentric", "check_sorted_load",
           "project_points"]

#: Barycentric coordinates given to :meth:`mjbem.organ.organ.Organ.apply_forces` must sum to 1
#: within this.
BARYCENTRIC_TOLERANCE = 1.0e-6

#: No load: ``(indices (0,) int, forces (0, 3) float)``.
NO_LOAD = (np.zeros(0, np.int64), np.zeros((0, 3)))

try:  # y += A X for CSR A and dense X, in place: SciPy's kernel behind csr @ dense.
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover
    _csr_matvecs = None


def check_forces(forces, name: str = "forces", unit: str = "N", item: str = "force") -> np.ndarray:
    """``(k, 3)`` finite floats (a ``(3,)`` vector is one row); ValueError naming the first bad
    row otherwise."""
    f = np.asarray(forces, dtype=float)
    if f.ndim == 1:
        f = f[None, :]
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name} must have shape (k, 3) ({unit}); got {np.shape(forces)}")
    bad = ~np.isfinite(f).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} must be finite; {item} {i} is {f[i].tolist()} "
                         f"({int(bad.sum())} non-finite in all)")
    return f


def check_indices(name: str, indices, k: int, size: int) -> np.ndarray:
    """``(k,)`` integers in ``[0, size)``, as int64."""
    idx = np.asarray(indices)
    if idx.ndim == 0:
        idx = idx[None]
    if idx.ndim != 1 or idx.shape[0] != k or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"{name} must be ({k},) integers, one per force; got {np.shape(indices)} {idx.dtype}")
    if k and (idx.min() < 0 or idx.max() >= size):
        i = int(np.flatnonzero((idx < 0) | (idx >= size))[0])
        raise ValueError(f"{name} must lie in [0, {size}); entry {i} is {int(idx[i])}")
    return idx.astype(np.int64)


def check_barycentric(barycentric, k: int) -> np.ndarray:
    """``(k, 3)`` finite barycentric coordinates whose rows sum to 1 (within
    :data:`BARYCENTRIC_TOLERANCE`)."""
    w = np.asarray(barycentric, dtype=float)
    if w.ndim == 1:
        w = w[None, :]
    if w.shape != (k, 3):
        raise ValueError(f"barycentric must have shape ({k}, 3); got {np.shape(barycentric)}")
    bad = ~np.isfinite(w).all(axis=1) | (np.abs(w.sum(axis=1) - 1.0) > BARYCENTRIC_TOLERANCE)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"barycentric coordinates must be finite and sum to 1; row {i} is {w[i].tolist()}")
    return w


def check_sorted_load(vertices, forces, n_vertices: int):
    """A load for :meth:`mjbem.organ.organ.Organ.set_load`: ``vertices (k,)`` integers,
    strictly increasing in ``[0, n_vertices)`` (as int64), ``forces (k, 3)`` finite (N)."""
    idx = np.asarray(vertices)
    f = np.asarray(forces, dtype=float)
    k = idx.shape[0] if idx.ndim == 1 else -1
    if k < 0 or idx.dtype.kind not in "iu" or f.shape != (k, 3):
        raise ValueError(f"set_load needs vertices (k,) integers and forces (k, 3); got "
                         f"{idx.shape} {idx.dtype} and {f.shape}")
    if k and (idx[0] < 0 or idx[-1] >= n_vertices or (k > 1 and np.any(idx[1:] <= idx[:-1]))):
        raise ValueError(f"vertices must be strictly increasing in [0, {n_vertices})")
    if not np.isfinite(f.sum()):
        raise ValueError(f"forces must be finite; got {int((~np.isfinite(f)).any(axis=1).sum())} "
                         "non-finite rows")
    return idx.astype(np.int64, copy=False), f


def project_points(vertices: np.ndarray, faces: np.ndarray, points, k: int):
    """Closest points of ``points (k, 3)`` (m) on the mesh: their faces ``(k,)`` and barycentric
    coordinates ``(k, 3)`` (clipped to the triangle, rows summing to 1)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim == 1:
        pts = pts[None, :]
    if pts.shape != (k, 3):
        raise ValueError(f"points must have shape ({k}, 3) (m); got {np.shape(points)}")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"points must be finite; point {i} is {pts[i].tolist()}")
    import trimesh

    from mjbem.surfaces.projector import Projector

    projector = Projector(vertices, faces)
    closest, tri = projector.closest_exact(pts)
    w = trimesh.triangles.points_to_barycentric(projector.triangles[tri], closest)
    w = np.clip(w, 0.0, None)
    return tri.astype(np.int64), w / w.sum(axis=1, keepdims=True)


class NodalLoad:
    """Nodal forces on the coarse vertices (N, world frame, before the mask).

    Attributes
    ----------
    forces : (n, 3) float
        The forces; zero except at the touched vertices.
    touched : list of (k,) int arrays
        Vertex ids written since the last clear.
    unique : bool
        ``touched`` is one sorted array of distinct ids.
    """

    def __init__(self, n_vertices: int):
        self.forces = np.zeros((n_vertices, 3))
        self.touched: list[np.ndarray] = []
        self.unique = True

    def add(self, idx: np.ndarray, f: np.ndarray) -> bool:
        """Add forces ``f (k, 3)`` at vertices ``idx (k,)`` (repeats allowed); whether the load
        changed (``k > 0``)."""
        if idx.size == 0:
            return False
        np.add.at(self.forces, idx, f)
        self.touched.append(idx)
        self.unique = False
        return True

    def clear(self) -> bool:
        """Remove the whole load; whether there was one to remove."""
        if not self.touched:
            return False
        for touched in self.touched:
            self.forces[touched] = 0.0
        self.touched = []
        self.unique = True
        return True

    def replace(self, idx: np.ndarray, f: np.ndarray) -> None:
        """After :meth:`clear`: the load ``f (k, 3)`` at strictly increasing vertices ``idx``."""
        self.forces[idx] = f
        self.touched = [idx]
        self.unique = True

    def current(self) -> tuple[np.ndarray, np.ndarray]:
        """``(indices (m,), forces (m, 3))``: the loaded vertices, sorted, and a copy of their
        forces."""
        if not self.touched:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        idx = np.unique(np.concatenate(self.touched))
        return idx, self.forces[idx].copy()

    def any_nonzero(self) -> bool:
        """Whether any touched vertex carries a nonzero force."""
        return bool(self.touched) and bool(np.any(self.forces[np.concatenate(self.touched)] != 0.0))

    def on_free(self, fixed: np.ndarray):
        """The load split at the support.

        Parameters
        ----------
        fixed : (n,) bool
            Held vertices.

        Returns
        -------
        idx : (k,) int
            Free vertices with a nonzero force, sorted.
        f : (k, 3) float
            Their forces (N).
        held : (3,) float or None
            Total force on held vertices (it goes straight into the support); None when no held
            vertex is loaded.
        """
        if not self.touched:
            return NO_LOAD[0], NO_LOAD[1], None
        if len(self.touched) == 1 and self.unique:   # set_load: sorted, distinct
            idx = self.touched[0]
        else:
            idx = np.unique(np.concatenate(self.touched))
            self.touched = [idx]
        self.unique = True
        f = self.forces[idx]
        held = fixed[idx]
        held_force = None
        if held.any():
            held_force = f[held].sum(axis=0)
            idx, f = idx[~held], f[~held]
        nonzero = np.any(f != 0.0, axis=1)
        if not nonzero.all():
            idx, f = idx[nonzero], f[nonzero]
        return idx, f, held_force

    def reset(self) -> None:
        """No load."""
        self.forces[...] = 0.0
        self.touched = []
        self.unique = True

    def snapshot(self) -> dict:
        """Copies of the state, as :class:`mjbem.organ.organ.OrganState` fields."""
        return {"load": self.forces.copy(), "touched": [t.copy() for t in self.touched],
                "touched_unique": self.unique}

    def restore(self, load, touched, touched_unique: bool) -> None:
        """Back to a :meth:`snapshot`."""
        self.forces[...] = load
        self.touched = [t.copy() for t in touched]
        self.unique = len(self.touched) <= 1 and touched_unique


class TargetMap:
    """Load on the free coarse vertices -> particle targets ``rest + B_free u_free``.

    Parameters
    ----------
    B : (p, n) scipy.sparse matrix
        Coarse vertex displacements -> particle displacements (barycentric).
    free : (n_free,) int
        Free coarse vertices, increasing.
    rest : (p, 3) float
        Particle rest positions (m); read, never written.
    """

    def __init__(self, B, free: np.ndarray, rest: np.ndarray):
        B_free = B[:, free].tocsr()
        B_free.sort_indices()
        B_free.data = B_free.data.astype(np.float64)
        B_free.indices = B_free.indices.astype(np.int64)
        B_free.indptr = B_free.indptr.astype(np.int64)
        self.B_free = B_free
        self.free = free
        self.rest = rest
        self.n_vertices = B.shape[1]
        self.use(None, None, None)

    def use(self, compliance, response, mask) -> None:
        """The operator a load goes through: ``response`` (the compliance with the mask folded
        in) when not None, else ``mask`` (if any) then ``compliance``."""
        self.compliance, self.response, self.mask = compliance, response, mask
        self.fast = hasattr(compliance, "free_displacement")
        self.product = self._compiled_product()

    def _compiled_product(self):
        """``(unit, position, 1/E)`` for :func:`targets_kernel` when the operator a load goes
        through is a :class:`mjbem.bem.operator.Compliance` (its float32 ``unit_operator`` over
        the free vertices, these free vertices), else None (the operator's own product)."""
        op = self.response if self.response is not None else (
            self.compliance if self.mask is None else None)
        unit = getattr(op, "unit_operator", None)
        free = getattr(op, "free", None)
        if unit is None or free is None or not np.array_equal(np.asarray(free), self.free):
            return None
        unit = np.asarray(unit)
        if unit.dtype != np.float32 or unit.shape != (3 * len(self.free), 3 * len(self.free)):
            return None
        position = np.full(self.n_vertices, -1, np.int64)
        position[self.free] = np.arange(len(self.free))
        return unit, position, 1.0 / float(op.young_modulus)

    def compute(self, idx: np.ndarray, f: np.ndarray, out: np.ndarray) -> None:
        """Particle targets (into ``out (p, 3)``) for forces ``f (k, 3)`` at free vertices
        ``idx (k,)`` (k > 0)."""
        if self.product is not None:               # compiled: rows of the unit operator,
            unit, position, inv_e = self.product    # then the barycentric map, one pass
            B = self.B_free
            targets_kernel(unit, position, inv_e, idx, f, B.indptr, B.indices, B.data,
                           self.rest, out)
            return
        if self.response is not None:
            u_free = self.response.free_displacement(idx, f).reshape(-1, 3)
        else:
            if self.mask is not None:
                idx, f = self.mask.spread(idx, f)
            if self.fast:
                u_free = self.compliance.free_displacement(idx, f).reshape(-1, 3)
            else:
                u_free = self.compliance.displacement(f, indices=idx)[self.free]
        self.targets_for(u_free, out)

    def displacement(self, idx: np.ndarray, f: np.ndarray) -> np.ndarray:
        """``(n, 3)`` coarse displacement (m) of forces ``f (k, 3)`` at free vertices ``idx``,
        through the same operator as :meth:`compute`."""
        if self.response is not None:
            return self.response.displacement(f, indices=idx)
        if self.mask is not None and idx.size:
            idx, f = self.mask.spread(idx, f)
        return self.compliance.displacement(f, indices=idx)

    def targets_for(self, free_displacements, out=None) -> np.ndarray:
        """``rest + B_free u_free`` without temporaries (see
        :meth:`mjbem.organ.organ.Organ.targets_for`)."""
        B = self.B_free
        u = np.ascontiguousarray(free_displacements, dtype=np.float64).reshape(-1, 3)
        if u.shape[0] != B.shape[1]:
            raise ValueError(f"free_displacements must be ({B.shape[1]}, 3); got {u.shape}")
        if out is None:
            out = np.empty_like(self.rest)
        if _csr_matvecs is None:  # pragma: no cover - private SciPy API moved
            np.add(self.rest, B @ u, out=out)
            return out
        np.copyto(out, self.rest)
        _csr_matvecs(B.shape[0], B.shape[1], 3, B.indptr, B.indices, B.data, u.reshape(-1),
                     out.reshape(-1))
        return out


@njit(cache=True)
def targets_kernel(unit, position, inv_e, idx, f, indptr, indices, data, rest, targets):
    """Compiled load -> particle targets: ``u = sum_r f_r / E * unit[3 position(v_r) + a]`` in
    float32 (as :meth:`mjbem.bem.operator.Compliance.free_displacement`, row by row, in the same
    order), then ``targets = rest + B_free u`` (as :meth:`TargetMap.targets_for`, in the same
    order). ``position[v]`` is vertex ``v``'s row block in ``unit`` (-1: held, skipped)."""
    m = unit.shape[1]
    u = np.zeros(m, np.float32)
    for r in range(idx.shape[0]):
        p = position[idx[r]]
        if p < 0:
            continue
        for a in range(3):
            w = np.float32(f[r, a] * inv_e)
            row = unit[3 * p + a]
            for j in range(m):
                u[j] += w * row[j]
    for i in range(rest.shape[0]):
        t0, t1, t2 = rest[i, 0], rest[i, 1], rest[i, 2]
        for q in range(indptr[i], indptr[i + 1]):
            c = indices[q]
            b = data[q]
            t0 += b * np.float64(u[3 * c])
            t1 += b * np.float64(u[3 * c + 1])
            t2 += b * np.float64(u[3 * c + 2])
        targets[i, 0], targets[i, 1], targets[i, 2] = t0, t1, t2
