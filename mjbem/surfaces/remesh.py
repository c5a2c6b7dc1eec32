"""The coarse physics mesh: quadric decimation and isotropic remeshing onto the fine surface
(Botsch & Kobbelt 2004), to an exact vertex count with well-shaped triangles (:func:`remesh`).

Every pass keeps a closed, consistently oriented manifold: long edges split, short edges
collapsed (link condition, no fold, no needle), valence and angle flips on near-planar pairs,
tangential relaxation with every vertex projected back onto the input surface
(:class:`mjbem.surfaces.projector.Projector`).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from mjbem import checks
from mjbem._optional import require
from mjbem.constants import TINY
from mjbem.surfaces.meshcheck import check_surface
from mjbem.surfaces.projector import Projector
from mjbem.surfaces.quality import face_normals, min_corner_angle
from mjbem.surfaces.repair import compact, half_edges

__all__ = ["remesh", "decimate", "faces_for", "MIN_COARSE_VERTICES"]

#: Fewest coarse vertices accepted (a coarser BEM mesh is not a useful organ).
MIN_COARSE_VERTICES = 20

#: Isotropic remeshing (Botsch & Kobbelt 2004): split edges longer than ``4/3 L``, collapse
#: edges shorter than ``4/5 L``, ``L`` the target edge length of the requested vertex count.
SPLIT_RATIO = 4.0 / 3.0
COLLAPSE_RATIO = 4.0 / 5.0
REMESH_ITERATIONS = 10
UNTANGLE_ITERATIONS = 5
RELAX_ITERATIONS = 20
COUNT_ADJUST_ROUNDS = 30

#: A face is folded when its normal is more than FOLD_DEG from the reference surface normal.
FOLD_DEG = 60.0

#: Collapses may turn a neighbouring face's normal by at most this much.
COLLAPSE_MAX_TURN_DEG = 40.0

#: A collapse may not create an angle below this unless it improves on the old faces.
COLLAPSE_MIN_ANGLE_DEG = 15.0

#: Flips only where both the old and new triangle pairs are this close to planar.
FLIP_MAX_DIHEDRAL_DEG = 45.0

#: An angle-improving flip must raise the pair's minimum angle by at least this much.
FLIP_MIN_GAIN_DEG = 0.01


def faces_for(n_vertices, euler):
    """Face count of a closed triangle mesh with ``n_vertices`` and Euler characteristic."""
    return 2 * (n_vertices - euler)


def decimate(vertices, faces, target_faces):
    """Quadric decimation (fast-simplification) to about ``target_faces``; returns a valid mesh.

    Falls back to gentler targets, and finally to the input, if the result is not a closed
    manifold (the remesher's collapses then do the rest).
    """
    if faces.shape[0] <= target_faces:
        return vertices, faces
    fs = require("fast_simplification", "mesh")
    for factor in (1, 2, 4):
        target = min(faces.shape[0], factor * target_faces)
        if target >= faces.shape[0]:
            break
        v, f = fs.simplify(np.ascontiguousarray(vertices, dtype=np.float64),
                           np.ascontiguousarray(faces, dtype=np.int32), target_count=int(target))
        v, f = compact(np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64))
        try:
            return check_surface(v, f)
        except ValueError:
            continue
    return vertices, faces


# --------------------------------------------------------------------------------------------
# half-edges of a closed oriented manifold
# --------------------------------------------------------------------------------------------


def _twins(faces):
    """Twin half-edges ``(h1, h2)`` of a closed, consistently oriented manifold mesh.

    Half-edge ``h = 3 * face + slot`` runs from ``faces[face, slot]`` to the next corner;
    ``h1`` runs from the lower to the higher vertex index of its edge, ``h2`` back.
    """
    _, tail, head, key, order = half_edges(faces)
    ha, hb = order[0::2], order[1::2]
    if (key[ha] != key[hb]).any() or (tail[ha] == tail[hb]).any():
        raise RuntimeError("internal error: the working mesh is no longer a closed oriented manifold")
    swap = tail[ha] > head[ha]
    return np.where(swap, hb, ha), np.where(swap, ha, hb)


def _edges(faces):
    """Edges of a closed mesh: twin half-edges, endpoints ``a < b``, opposite corners ``c, d``.

    Face ``h1 // 3`` is ``(a, b, c)`` and face ``h2 // 3`` is ``(b, a, d)`` up to rotation.
    """
    h1, h2 = _twins(faces)
    corner = lambda h, shift: faces[h // 3, (h % 3 + shift) % 3]  # noqa: E731
    return h1, h2, corner(h1, 0), corner(h1, 1), corner(h1, 2), corner(h2, 2)


# --------------------------------------------------------------------------------------------
# split, collapse, flip, relax
# --------------------------------------------------------------------------------------------


def _split_long(v, f, lmax, limit=None):
    """Split edges longer than ``lmax`` at their midpoints (longest first, faces disjoint)."""
    h1, h2, a, b, _, _ = _edges(f)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    cand = np.flatnonzero(length > lmax)
    cand = cand[np.argsort(-length[cand], kind="stable")]
    used = np.zeros(f.shape[0], dtype=bool)
    chosen = []
    for e in cand:
        f1, f2 = h1[e] // 3, h2[e] // 3
        if used[f1] or used[f2]:
            continue
        used[f1] = used[f2] = True
        chosen.append(e)
        if limit is not None and len(chosen) >= limit:
            break
    if not chosen:
        return v, f
    chosen = np.asarray(chosen)
    mid = v.shape[0] + np.arange(chosen.size)
    out, extra = f.copy(), []
    for hs in (h1[chosen], h2[chosen]):
        fi, k = hs // 3, hs % 3
        p, q, r = f[fi, k], f[fi, (k + 1) % 3], f[fi, (k + 2) % 3]
        out[fi] = np.column_stack([p, mid, r])
        extra.append(np.column_stack([mid, q, r]))
    return np.vstack([v, 0.5 * (v[a[chosen]] + v[b[chosen]])]), np.vstack([out] + extra)


def _csr(rows, cols, n_rows, n_cols):
    m = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_rows, n_cols))
    m.sum_duplicates()
    m.sort_indices()
    return m.indptr, m.indices


def _collapse_short(v, f, lmin, lmax, limit=None):
    """Collapse edges shorter than ``lmin`` to their midpoints (shortest first).

    A collapse must keep the mesh manifold (link condition: the endpoints share exactly the two
    opposite vertices; no vertex drops below valence 3), may not create edges longer than
    ``lmax``, turn a neighbouring face by more than :data:`COLLAPSE_MAX_TURN_DEG`, or create an
    angle below :data:`COLLAPSE_MIN_ANGLE_DEG` that is worse than before. The 1-rings of the
    collapsed edges are locked for the rest of the pass, so every check sees current geometry.
    """
    n = v.shape[0]
    h1, h2, a, b, c, d = _edges(f)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    cand = np.flatnonzero(length < lmin)
    cand = cand[np.argsort(length[cand], kind="stable")]
    if cand.size == 0:
        return v, f
    nb_ptr, nb_idx = _csr(np.r_[a, b], np.r_[b, a], n, n)
    vf_ptr, vf_idx = _csr(f.ravel(), np.repeat(np.arange(f.shape[0]), 3), n, f.shape[0])
    valence = np.diff(nb_ptr).astype(np.int64)
    fn, _ = face_normals(v, f)
    cos_turn = math.cos(math.radians(COLLAPSE_MAX_TURN_DEG))
    min_angle = math.radians(COLLAPSE_MIN_ANGLE_DEG)
    v = v.copy()
    locked = np.zeros(n, dtype=bool)
    removed = np.zeros(f.shape[0], dtype=bool)
    mapping = np.arange(n)
    done = 0
    for e in cand:
        ai, bi, ci, di = a[e], b[e], c[e], d[e]
        if locked[ai] or locked[bi] or valence[ci] <= 3 or valence[di] <= 3:
            continue
        if valence[ai] + valence[bi] - 4 < 3:
            continue
        na = nb_idx[nb_ptr[ai]:nb_ptr[ai + 1]]
        nb = nb_idx[nb_ptr[bi]:nb_ptr[bi + 1]]
        if np.intersect1d(na, nb, assume_unique=True).size != 2:
            continue
        f1, f2 = h1[e] // 3, h2[e] // 3
        ring = np.union1d(vf_idx[vf_ptr[ai]:vf_ptr[ai + 1]], vf_idx[vf_ptr[bi]:vf_ptr[bi + 1]])
        ring = ring[(ring != f1) & (ring != f2)]
        mid = 0.5 * (v[ai] + v[bi])
        tri = f[ring]
        old = v[tri]
        new = np.where(((tri == ai) | (tri == bi))[..., None], mid, old)
        normal = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
        norm = np.linalg.norm(normal, axis=1)
        if (norm <= 0.0).any() or (np.einsum("ij,ij->i", normal / norm[:, None], fn[ring]) < cos_turn).any():
            continue
        others = np.setdiff1d(np.union1d(na, nb), [ai, bi])
        if np.linalg.norm(v[others] - mid, axis=1).max() > lmax:
            continue
        worst = min_corner_angle(new[:, 0], new[:, 1], new[:, 2]).min()
        if worst < min_angle and worst < min_corner_angle(old[:, 0], old[:, 1], old[:, 2]).min():
            continue
        v[ai] = mid
        mapping[bi] = ai
        removed[f1] = removed[f2] = True
        locked[na] = locked[nb] = True
        valence[ai] += valence[bi] - 4
        valence[ci] -= 1
        valence[di] -= 1
        done += 1
        if limit is not None and done >= limit:
            break
    if done == 0:
        return v, f
    return compact(v, mapping[f][~removed])


def _flip_edges(v, f, mode):
    """Flip edges that reduce the valence deviation from 6 (``"valence"``) or raise the smaller
    minimum angle of their two triangles (``"angle"``), where the triangle pair is near planar."""
    h1, h2, a, b, c, d = _edges(f)
    n = v.shape[0]
    valence = np.bincount(np.r_[a, b], minlength=n).astype(np.int64)
    pa, pb, pc, pd = v[a], v[b], v[c], v[d]
    if mode == "valence":
        gain = ((valence[a] - 6) ** 2 + (valence[b] - 6) ** 2 + (valence[c] - 6) ** 2 + (valence[d] - 6) ** 2
                - (valence[a] - 7) ** 2 - (valence[b] - 7) ** 2 - (valence[c] - 5) ** 2 - (valence[d] - 5) ** 2)
        gain = gain.astype(float)
        ok = gain > 0
    else:
        old = np.minimum(min_corner_angle(pa, pb, pc), min_corner_angle(pb, pa, pd))
        gain = np.minimum(min_corner_angle(pa, pd, pc), min_corner_angle(pd, pb, pc)) - old
        ok = gain > math.radians(FLIP_MIN_GAIN_DEG)
    unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=1), TINY)[:, None]  # noqa: E731
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    n1, n2 = unit(np.cross(pb - pa, pc - pa)), unit(np.cross(pa - pb, pd - pb))
    n3, n4 = unit(np.cross(pd - pa, pc - pa)), unit(np.cross(pb - pd, pc - pd))
    mean = unit(n1 + n2)
    cos_max = math.cos(math.radians(FLIP_MAX_DIHEDRAL_DEG))
    ok &= (dot(n1, n2) > cos_max) & (dot(n3, n4) > cos_max)
    ok &= (dot(n3, mean) > cos_max) & (dot(n4, mean) > cos_max)
    ok &= (valence[a] > 3) & (valence[b] > 3)
    new_key = np.minimum(c, d) * n + np.maximum(c, d)
    ok &= ~np.isin(new_key, a * n + b)
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return f
    cand = cand[np.argsort(-gain[cand], kind="stable")]
    used = np.zeros(f.shape[0], dtype=bool)
    made = set()
    chosen = []
    for e in cand:
        f1, f2 = h1[e] // 3, h2[e] // 3
        ae, be, ce, de = a[e], b[e], c[e], d[e]
        if used[f1] or used[f2] or valence[ae] <= 3 or valence[be] <= 3 or new_key[e] in made:
            continue
        if mode == "valence":
            before = (valence[ae] - 6) ** 2 + (valence[be] - 6) ** 2 + (valence[ce] - 6) ** 2 + (valence[de] - 6) ** 2
            after = (valence[ae] - 7) ** 2 + (valence[be] - 7) ** 2 + (valence[ce] - 5) ** 2 + (valence[de] - 5) ** 2
            if after >= before:
                continue
        used[f1] = used[f2] = True
        made.add(int(new_key[e]))
        valence[ae] -= 1
        valence[be] -= 1
        valence[ce] += 1
        valence[de] += 1
        chosen.append(e)
    if not chosen:
        return f
    chosen = np.asarray(chosen)
    f = f.copy()
    f[h1[chosen] // 3] = np.column_stack([a[chosen], d[chosen], c[chosen]])
    f[h2[chosen] // 3] = np.column_stack([d[chosen], b[chosen], c[chosen]])
    return f


def _not_folded(v, f, normals):
    """Faces whose normal is within FOLD_DEG of the reference normals at their corners."""
    fn, _ = face_normals(v, f)
    ref = normals[f].sum(axis=1)
    ref /= np.maximum(np.linalg.norm(ref, axis=1), TINY)[:, None]
    return np.einsum("ij,ij->i", fn, ref) > math.cos(math.radians(FOLD_DEG))


def _relax(v, f, projector, tangential=True):
    """Move every vertex to the mean of its neighbours (in the tangent plane of the reference
    surface), project it back onto the surface, and undo moves that fold a good face."""
    n = v.shape[0]
    _, _, a, b, _, _ = _edges(f)
    total = np.zeros((n, 3))
    np.add.at(total, a, v[b])
    np.add.at(total, b, v[a])
    delta = total / np.bincount(np.r_[a, b], minlength=n)[:, None] - v
    _, normal = projector.project(v)
    if tangential:
        delta -= np.einsum("ij,ij->i", delta, normal)[:, None] * normal
    new, new_normal = projector.project(v + delta)
    good_before = _not_folded(v, f, normal)
    for _ in range(3):
        bad = good_before & ~_not_folded(new, f, new_normal)
        if not bad.any():
            break
        back = np.unique(f[bad].ravel())
        new[back], new_normal[back] = v[back], normal[back]
    return new


# --------------------------------------------------------------------------------------------
# the remesher
# --------------------------------------------------------------------------------------------


def remesh(vertices, faces, n_vertices: int, *, iterations: int = REMESH_ITERATIONS,
           relax_iterations: int = RELAX_ITERATIONS):
    """Isotropic remesh of a closed surface to exactly ``n_vertices`` well-shaped triangles.

    Quadric decimation to the target face count, an untangling pass (Laplacian smoothing with
    projection, which removes the decimator's fold-overs), then Botsch-Kobbelt iterations
    (split long / collapse short edges, valence flips, tangential relaxation, projection onto
    the input surface) with the target edge length steered towards the vertex count, an exact
    count adjustment, and angle-improving flips with relaxation.

    Parameters
    ----------
    vertices : (n, 3) float
        Closed, manifold, outward input surface (m): the reference the result lies on.
    faces : (f, 3) int
    n_vertices : int
        Vertex count of the result.
    iterations, relax_iterations : int
        Remeshing and final relaxation rounds.

    Returns
    -------
    vertices : (n_vertices, 3) float
        On the input surface (m).
    faces : (2 (n_vertices - euler), 3) int
        Outward triangles; the Euler characteristic (topology) of the input is kept.
    """
    vertices, faces = check_surface(vertices, faces)
    n_vertices = checks.count("n_vertices", n_vertices, MIN_COARSE_VERTICES)
    euler = vertices.shape[0] - faces.shape[0] // 2  # V - E + F with E = 3F/2
    n_faces = faces_for(n_vertices, euler)
    if n_faces < 4:
        raise ValueError(f"{n_vertices} vertices are too few for a surface with Euler characteristic {euler}")
    projector = Projector(vertices, faces)
    _, area = face_normals(vertices, faces)
    length = math.sqrt(4.0 * area.sum() / (math.sqrt(3.0) * n_faces))
    v, f = decimate(vertices, faces, n_faces)
    for _ in range(UNTANGLE_ITERATIONS):
        v = _relax(v, f, projector, tangential=False)
    for _ in range(iterations):
        v, f = _split_long(v, f, SPLIT_RATIO * length)
        v, f = _collapse_short(v, f, COLLAPSE_RATIO * length, SPLIT_RATIO * length)
        f = _flip_edges(v, f, "valence")
        v = _relax(v, f, projector)
        length *= math.sqrt(v.shape[0] / n_vertices)
    for _ in range(COUNT_ADJUST_ROUNDS):
        excess = v.shape[0] - n_vertices
        if excess == 0:
            break
        if excess > 0:
            v, f = _collapse_short(v, f, np.inf, SPLIT_RATIO * length, limit=excess)
        else:
            v, f = _split_long(v, f, 0.0, limit=-excess)
        f = _flip_edges(v, f, "valence")
        v = _relax(v, f, projector)
    if v.shape[0] != n_vertices:
        raise RuntimeError(f"remeshing reached {v.shape[0]} vertices, not {n_vertices}")
    for _ in range(relax_iterations):
        f = _flip_edges(v, f, "angle")
        v = _relax(v, f, projector)
    return v, f
