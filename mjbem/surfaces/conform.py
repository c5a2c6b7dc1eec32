"""Coarse BEM meshes whose edges follow a held region's boundary, graded towards it.

A BEM that holds the vertices a geometric rule selects (:func:`mjbem.surfaces.held.held_points`) puts
the held region's edge up to half an edge length away from the true boundary, differently at
every resolution; the boundary is a stress singularity (traction ~ r^(-1/2)), so that error
dominates at ~1000 vertices and does not fall steadily with n. This module makes the mesh
*conform* to the boundary (every edge lies on one side of it or on it, so the held region is a
union of triangles) and *grades* it towards the boundary, as the FEM reference's surface is
(:mod:`mjbem.reference.organ_patch`) and as :func:`mjbem.reference.fem._graded_mesh` does for the clamped
benchmark.

The held region's level set (:func:`mjbem.surfaces.held.level_set`)
    ``phi(x, n) = min over regions of max(g(x), c (min_cos - n . N))``: negative inside, with
    ``g`` the region's signed geometric distance (ball ``|x - c| - r``; slab ``|s| - w``;
    halfspace ``-s``; ``all``: ``-inf``) and the normal condition (if any) scaled by a length
    ``c`` (only its sign matters for the boundary). ``phi < 0`` exactly where
    :func:`mjbem.surfaces.held.held_points` holds the point. The normal ``n`` of a point is that
    of the fine surface at its closest point (interpolated vertex normals,
    :class:`mjbem.surfaces.projector.Projector`), which is how the FEM reference decides its held
    nodes
    (:func:`mjbem.reference.organ_patch._held_rule_on_nodes`).

The mesh (:func:`conforming_mesh`)
    1. Conform (:func:`_conform`): for each edge whose endpoints lie strictly on opposite sides,
       the crossing is found by bisection along the edge (points projected onto the fine surface,
       sign of ``phi`` with the fine normals). An endpoint within a quarter of the edge of the
       crossing is moved onto it (the nearer one; never all three corners of a triangle onto the
       curve); the edges that still cross are split at the crossing (their triangles into two or
       three, :func:`mjbem.surfaces.refine.split_faces`). Vertices so placed are *on the curve*.
    2. Grade (only with ``edge_ratio < 1 / 1.4``; the default :data:`EDGE_RATIO` = 1 does not,
       see there why): triangles whose longest edge exceeds ``slack * min(h0, h_c + grading d)`` are
       bisected (conforming longest-edge bisection, :func:`mjbem.surfaces.refine.bisect`), ``d``
       the distance of the triangle from the boundary, ``h_c = edge_ratio h0`` and ``h0`` the
       base mesh's mean edge; new vertices are edge midpoints projected onto the fine surface,
       and each round is followed by step 1 (which puts the midpoints of curve edges back on the
       curve: their edges across it cross within a quarter of their length).
       Moves onto the curve that would give a triangle an angle below 15 degrees (or half its
       old smallest angle) or turn it over are refused (the edge is split instead), and after
       each pass edges of triangles with an angle below 20 degrees are flipped where that
       improves them, the two triangles are nearly coplanar and conformity is kept.
    3. Held: the vertices on the curve and those with ``phi < 0``.

The base mesh is the fine surface remeshed isotropically (:func:`mjbem.surfaces.remesh.remesh`) with
fewer vertices; with ``n_target`` its count is chosen (a few secant steps) so that the result has
about ``n_target`` vertices.
"""

from __future__ import annotations

import numpy as np

from mjbem.constants import TINY
from mjbem.surfaces.held import level_set
from mjbem.surfaces.projector import Projector
from mjbem.surfaces.refine import BISECT_SLACK, bisect_toward, edges_of, mean_edge, split_faces
from mjbem.surfaces.remesh import remesh

__all__ = ["level_set", "conforming_mesh", "EDGE_RATIO", "GRADING", "MIN_ANGLE_DEG"]

#: Edge length on the held-region boundary, as a fraction of the base mesh's mean edge ``h0``
#: (from ``1 / 1.4`` on: no grading, conforming only). Measured on the organ benchmark at ~1200
#: vertices (BEM error against the FEM reference, nu = 0.3 / 0.5; liver, kidney): 1.0 (conforming
#: only) 2.9 / 4.2 %, 3.6 / 4.0 %; 0.7 with grading 0.5: 3.1 / 4.4 %, 3.7 / 4.2 %; 0.5 with
#: grading 0.5: 7.1 / 8.2 %, 5.8 / 6.1 %; 0.3 with grading 1.0: 4.7 / 5.4 %, 6.0 / 6.2 %.
#: Unlike the clamped benchmark (:data:`mjbem.reference.fem.BEM_CLAMP_EDGE_RATIO`), grading
#: does not pay on the organs: their rule's boundary is ragged at the fine surface's scale
#: (normal conditions on noisy normals), and the finer the mesh follows it the more vertices it
#: spends on the noise and takes from the free surface.
EDGE_RATIO = 1.0
#: Growth of the target edge length per unit distance from the boundary (up to ``h0``).
GRADING = 0.5
#: Of an edge crossing the boundary, an endpoint this close (fraction of the edge) is moved onto
#: the crossing instead of splitting the edge.
_SNAP_FRACTION = 0.25
#: Bisection steps for a crossing along an edge (2**-30 of the edge).
_CROSSING_STEPS = 30
#: A move onto the boundary is refused if a triangle around the vertex would get an angle below
#: this (degrees); the edge is split instead.
_SNAP_MIN_ANGLE_DEG = 15.0
#: Edge flips improve triangles with an angle below this (degrees) where the two triangles'
#: normals agree to this cosine (:func:`_improve_by_flips`).
_FLIP_BELOW_DEG = 20.0
_FLIP_MIN_NORMAL_COS = 0.95
#: Smallest triangle angle accepted in the result (degrees); below it :func:`conforming_mesh`
#: raises (a needle ruins the BEM's near-field integration).
MIN_ANGLE_DEG = 1.0
#: Relative tolerance on the vertex count for ``n_target`` (and secant steps allowed).
_COUNT_RTOL = 0.08
_COUNT_STEPS = 5
#: The base mesh keeps at least this fraction of ``n_target`` (the far field's resolution).
_MIN_BASE_FRACTION = 0.25


class _Field:
    """The rule's held/free side of points near the fine surface, with the fine normals."""

    def __init__(self, fine_vertices, fine_faces, rule):
        self.projector = Projector(np.asarray(fine_vertices, float), np.asarray(fine_faces, np.int64))
        self.rule = rule

    def project(self, points):
        return self.projector.project(np.asarray(points, dtype=float).reshape(-1, 3))

    def inside(self, points):
        """``(m,)`` bool: ``phi < 0`` at the points' closest fine-surface points."""
        x, n = self.project(points)
        return level_set(x, n, self.rule) < 0.0

    def crossing(self, a, b):
        """Fraction ``t`` (k,) along segments ``a -> b`` (k, 3) where the side changes (``a``
        and ``b`` on opposite sides), by bisection of the projected points."""
        lo, hi = np.zeros(len(a)), np.ones(len(a))
        side_a = self.inside(a)
        for _ in range(_CROSSING_STEPS):
            t = 0.5 * (lo + hi)
            same = self.inside(a + t[:, None] * (b - a)) == side_a
            lo = np.where(same, t, lo)
            hi = np.where(same, hi, t)
        return 0.5 * (lo + hi)


# --------------------------------------------------------------------------------------------
# conforming and grading
# --------------------------------------------------------------------------------------------


def _sides(field, vertices, on_curve):
    """-1 inside, +1 outside, 0 on the curve."""
    s = np.where(field.inside(vertices), -1, 1)
    s[on_curve] = 0
    return s


def _conform(field, vertices, faces, on_curve):
    """One conforming pass (step 1 of the module docstring): ``(vertices, faces, on_curve)``
    with no edge whose endpoints lie strictly on opposite sides."""
    edges, _ = edges_of(faces)
    s = _sides(field, vertices, on_curve)
    crossing = np.flatnonzero(s[edges[:, 0]] * s[edges[:, 1]] < 0)
    if len(crossing) == 0:
        return vertices, faces, on_curve
    a, b = edges[crossing, 0], edges[crossing, 1]
    t = field.crossing(vertices[a], vertices[b])
    point = field.project(vertices[a] + t[:, None] * (vertices[b] - vertices[a]))[0]
    vertices, on_curve = vertices.copy(), on_curve.copy()
    # Candidate moves: the nearer endpoint, when within a quarter of the edge; per vertex the
    # closest crossing wins.
    gap = np.minimum(t, 1.0 - t)
    mover = np.where(t <= 0.5, a, b)
    ok = np.flatnonzero(gap < _SNAP_FRACTION)
    order = ok[np.argsort(gap[ok], kind="stable")]
    target = np.full(len(vertices), -1)
    for k in order[::-1]:  # closest last: it overwrites
        target[mover[k]] = k
    chosen = target >= 0
    idx = _acceptable_moves(vertices, faces, np.flatnonzero(chosen), point[target[chosen]])
    vertices[idx] = point[target[idx]]
    on_curve[idx] = True
    s[idx] = 0
    # Split the edges that still cross (their endpoints did not move, so t still holds).
    still = (s[a] * s[b]) < 0
    if not still.any():
        return vertices, faces, on_curve
    new_vertex = np.full(len(edges), -1)
    new_vertex[crossing[still]] = len(vertices) + np.arange(int(still.sum()))
    vertices = np.vstack([vertices, point[still]])
    on_curve = np.concatenate([on_curve, np.ones(int(still.sum()), dtype=bool)])
    faces = split_faces(faces, new_vertex, vertices)
    return vertices, _improve_by_flips(vertices, faces, _sides(field, vertices, on_curve)), on_curve


def _face_quality(vertices, faces):
    """Smallest angle (degrees) and unit normal of each face."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), TINY)
    worst = np.full(len(faces), 180.0)
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", u, w) / np.maximum(
            np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), TINY)
        worst = np.minimum(worst, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return worst, normal


def _acceptable_moves(vertices, faces, idx, new_positions):
    """The subset of the vertices ``idx`` that may move to ``new_positions`` together without a
    triangle turning over (normal rotated by more than 60 degrees) or getting an angle below
    :data:`_SNAP_MIN_ANGLE_DEG` (or below half its old smallest angle, if that is smaller)."""
    idx = np.asarray(idx, dtype=np.int64)
    moving = np.zeros(len(vertices), dtype=bool)
    moving[idx] = True
    touched = np.flatnonzero(moving[faces].any(axis=1))
    sub = faces[touched]
    old_angle, old_normal = _face_quality(vertices, sub)
    floor = np.minimum(_SNAP_MIN_ANGLE_DEG, 0.5 * old_angle)
    position = np.zeros((len(vertices), 3))
    position[idx] = new_positions
    while True:
        moved = vertices.copy()
        moved[moving] = position[moving]
        angle, normal = _face_quality(moved, sub)
        bad = (angle < floor) | (np.einsum("ij,ij->i", normal, old_normal) < 0.5)
        bad &= moving[sub].any(axis=1)
        if not bad.any():
            return np.flatnonzero(moving)
        # In each bad triangle, keep the smallest move and refuse the others'... one at a time:
        # refuse the largest move of the triangle.
        tri = sub[bad]
        step = np.where(moving[tri], np.linalg.norm(position[tri] - vertices[tri], axis=-1), -1.0)
        moving[tri[np.arange(len(tri)), np.argmax(step, axis=1)]] = False


def _tri_min_angle(p, q, r) -> float:
    """Smallest angle (degrees) of one triangle."""
    worst = 180.0
    for a, b, c in ((p, q, r), (q, r, p), (r, p, q)):
        u, w = b - a, c - a
        cos = float(u @ w) / max(float(np.linalg.norm(u) * np.linalg.norm(w)), TINY)
        worst = min(worst, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))))
    return worst


def _unit_normal(p, q, r) -> np.ndarray:
    n = np.cross(q - p, r - p)
    return n / max(float(np.linalg.norm(n)), TINY)


def _improve_by_flips(vertices, faces, sides, max_angle_deg: float = _FLIP_BELOW_DEG,
                      min_normal_cos: float = _FLIP_MIN_NORMAL_COS):
    """Flip edges of triangles with an angle below ``max_angle_deg`` where that raises the
    smaller of the two triangles' smallest angles, keeping conformity: an edge with both ends on
    the boundary (``sides == 0``) is not flipped, and a new edge may not join strictly opposite
    sides; the two triangles must be nearly coplanar (normals' cosine above
    ``min_normal_cos``), so the surface does not change shape. Returns new faces."""
    faces = faces.copy()
    quality, _ = _face_quality(vertices, faces)
    if quality.min() >= max_angle_deg:
        return faces
    half = {}
    for k, (a, b, c) in enumerate(faces):
        half[(a, b)] = k
        half[(b, c)] = k
        half[(c, a)] = k
    for _ in range(3):
        changed = False
        for k in np.flatnonzero(quality < max_angle_deg):
            tri = faces[k]
            for slot in range(3):
                a, b = tri[slot], tri[(slot + 1) % 3]
                c = tri[(slot + 2) % 3]
                if sides[a] == 0 and sides[b] == 0:
                    continue
                j = half.get((b, a))
                if j is None or j == k:
                    continue
                other = faces[j]
                d = [x for x in other if x != a and x != b][0]
                if sides[c] * sides[d] < 0 or (c, d) in half or (d, c) in half:
                    continue
                p = vertices
                # (a, b, c) and (b, a, d) become (c, a, d) and (d, b, c): same orientation.
                new1, new2 = (c, a, d), (d, b, c)
                n1, n2, q1, q2 = (_unit_normal(p[x], p[y], p[z])
                                  for x, y, z in ((a, b, c), (b, a, d), new1, new2))
                if n1 @ n2 < min_normal_cos or q1 @ n1 < min_normal_cos or q2 @ n1 < min_normal_cos:
                    continue
                before = min(_tri_min_angle(*p[tri]), _tri_min_angle(*p[other]))
                after = min(_tri_min_angle(*p[list(new1)]), _tri_min_angle(*p[list(new2)]))
                if after <= before + 1e-9:
                    continue
                for e in ((a, b), (b, c), (c, a), (b, a), (a, d), (d, b)):
                    half.pop(e, None)
                faces[k], faces[j] = new1, new2
                for idx, (x, y, z) in ((k, new1), (j, new2)):
                    half[(x, y)] = idx
                    half[(y, z)] = idx
                    half[(z, x)] = idx
                quality[k] = _tri_min_angle(*p[list(new1)])
                quality[j] = _tri_min_angle(*p[list(new2)])
                changed = True
                break
        if not changed:
            break
    return faces


def _boundary_samples(field, fine_vertices, fine_faces):
    """Points on the held-region boundary of the fine surface, ``(k, 3)``: crossings of the fine
    edges whose vertices lie on opposite sides (for distances to the boundary)."""
    fv = np.asarray(fine_vertices, float)
    edges, _ = edges_of(np.asarray(fine_faces, np.int64))
    inside = field.inside(fv)
    mixed = edges[inside[edges[:, 0]] != inside[edges[:, 1]]]
    if len(mixed) == 0:
        return np.empty((0, 3))
    return 0.5 * (fv[mixed[:, 0]] + fv[mixed[:, 1]])


def _graded(field, vertices, faces, samples, h0, edge_ratio, grading):
    """Conform, then bisect towards the boundary (steps 1-2); returns
    ``(vertices, faces, on_curve)``."""
    from scipy.spatial import cKDTree

    on_curve = np.zeros(len(vertices), dtype=bool)
    vertices, faces, on_curve = _conform(field, vertices, faces, on_curve)
    if len(samples) == 0 or edge_ratio >= 1.0 / BISECT_SLACK:
        return vertices, faces, on_curve
    h_curve = edge_ratio * h0
    for _ in range(64):
        tree = cKDTree(np.vstack([samples, vertices[on_curve]]))
        refined = bisect_toward(vertices, faces, tree, h0, h_curve, grading,
                                lambda p: field.project(p)[0])
        if refined is None:
            break
        n_old = len(vertices)
        vertices, faces = refined
        on_curve = np.concatenate([on_curve, np.zeros(len(vertices) - n_old, dtype=bool)])
        vertices, faces, on_curve = _conform(field, vertices, faces, on_curve)
    return vertices, faces, on_curve


def _min_angle_deg(vertices, faces) -> float:
    tri = vertices[faces]
    worst = np.pi
    for k in range(3):
        u = tri[:, (k + 1) % 3] - tri[:, k]
        w = tri[:, (k + 2) % 3] - tri[:, k]
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        worst = min(worst, float(np.arccos(np.clip(cos, -1.0, 1.0)).min()))
    return float(np.degrees(worst))


def conforming_mesh(coarse_vertices, coarse_faces, fine_vertices, fine_faces, rule, *,
                    n_target: int | None = None, edge_ratio: float = EDGE_RATIO,
                    grading: float = GRADING, min_angle_deg: float = MIN_ANGLE_DEG):
    """A BEM mesh conforming to a held region's boundary and graded towards it.

    Parameters
    ----------
    coarse_vertices : (n, 3) float
        Base mesh (m), vertices on (or within a fraction of an edge of) the fine surface; its
        mean edge is ``h0``. Used as is unless ``n_target`` is given.
    coarse_faces : (f, 3) int
        Outward triangles of the base mesh.
    fine_vertices : (N, 3) float
        The body's fine surface (m): geometry, normals for the rule, and the surface every new
        vertex is projected onto.
    fine_faces : (F, 3) int
    rule : list of dict
        The held-region rule (:func:`mjbem.surfaces.held.held_points`).
    n_target : int, optional
        Wanted vertex count of the result: the base mesh is then remeshed from the fine surface
        (:func:`mjbem.surfaces.remesh.remesh`) with the count that gives about ``n_target`` vertices
        (within ~8 %), and ``coarse_vertices`` only seeds the first guess.
    edge_ratio : float
        Edge length on the boundary as a fraction of ``h0`` (1 or more: conforming only).
    grading : float
        Growth of the edge length per unit distance from the boundary (>= 0).
    min_angle_deg : float
        Smallest triangle angle accepted (degrees).

    Returns
    -------
    vertices : (m, 3) float
        On the fine surface (m).
    faces : (g, 3) int
        Outward triangles; closed, manifold (checked with :func:`mjbem.surfaces.meshcheck.check_surface`).
    fixed : (m,) bool
        Held vertices: those on the boundary and those inside the region (by the fine normals).

    Raises
    ------
    ValueError
        Bad arguments, or a result with a triangle sharper than ``min_angle_deg``.
    """
    from mjbem.surfaces.meshcheck import check_surface

    cv, cf = check_surface(coarse_vertices, coarse_faces)
    fv, ff = check_surface(fine_vertices, fine_faces)
    if not (np.isfinite(edge_ratio) and edge_ratio > 0):
        raise ValueError(f"edge_ratio must be a positive number, got {edge_ratio}")
    if not (np.isfinite(grading) and grading >= 0):
        raise ValueError(f"grading must be a non-negative number, got {grading}")
    field = _Field(fv, ff, rule)
    samples = _boundary_samples(field, fv, ff)

    def build(base_v, base_f, ratio=edge_ratio):
        base_v = field.project(base_v)[0]
        h0 = mean_edge(base_v, base_f)
        return _graded(field, base_v, base_f, samples, h0, ratio, grading)

    if n_target is None:
        v, f, on_curve = build(cv, cf)
    elif len(samples) == 0:      # the region does not cross the surface: nothing to follow
        v, f = remesh(fv, ff, int(n_target))
        v, on_curve = field.project(v)[0], np.zeros(len(v), dtype=bool)
    else:
        n_target = int(n_target)
        if n_target < 20:
            raise ValueError(f"n_target must be at least 20, got {n_target}")
        graded = edge_ratio < 1.0 / BISECT_SLACK
        n_base = int((0.4 if graded else 0.95) * n_target)
        tried = {}
        ratio = edge_ratio
        for _ in range(_COUNT_STEPS):
            n_base = min(max(n_base, int(_MIN_BASE_FRACTION * n_target), 20), n_target)
            if n_base in tried:
                break
            base = remesh(fv, ff, n_base)
            v, f, on_curve = build(*base, ratio)
            while (n_base <= int(_MIN_BASE_FRACTION * n_target) + 1
                   and len(v) > (1 + _COUNT_RTOL) * n_target and ratio < 1.0):
                # Even the coarsest allowed base mesh grows too much: coarser on the boundary.
                ratio = min(1.5 * ratio, 1.0)
                v, f, on_curve = build(*base, ratio)
            tried[n_base] = (len(v), v, f, on_curve)
            if abs(len(v) - n_target) <= _COUNT_RTOL * n_target:
                break
            # The added vertices scale about like the base count: proportional correction.
            n_base = int(round(n_base * n_target / len(v)))
        best = min(tried, key=lambda k: abs(tried[k][0] - n_target))
        _, v, f, on_curve = tried[best]
    v, f = check_surface(v, f)
    angle = _min_angle_deg(v, f)
    if not angle >= min_angle_deg:
        raise ValueError(f"conforming mesh has a triangle of {angle:.2f} degrees "
                         f"(< {min_angle_deg}); try a finer base mesh or a larger edge_ratio")
    fixed = on_curve | field.inside(v)
    return v, f, fixed
