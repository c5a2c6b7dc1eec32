"""The sub-element contact correction: the compliance between contact points at the scale of the
instrument's real contact patch (``contact="patch"``, the scenes' default; issue 11).

Why
---
A point load on an elastic surface has no finite stiffness: the displacement under it is
infinite, and the stiffness a tool feels comes from the area its load spreads over (Hertz:
``a = sqrt(R d)`` for a sphere; a flat punch: its footprint). The coarse BEM operator sees a
contact force as a nodal force on its linear (hat-shaped) traction, spread over the vertex's
element star, so its stiffness is that of the star (7-10 mm across), whatever the tool. The
paper's pressure mask fixes the loaded area instead (2 % of the vertices): both make the force
a function of the mesh, not of the tool.

What
----
The compliance between active contact points ``i, j`` (``A_ij``, m/N, along the constraint
directions) becomes the **unmasked coarse operator plus a local correction**::

    A_ij = A0_ij + dA_ij,
    dA_ij = s_ij / E* [ patch_j(|x_i - x_j|) - sum_m sum_k w_im w_jk H(k, x_m) ] taper(|x_i - x_j|)

- ``A0``: the coarse operator (:class:`~mjbem.plugin.compliance.MaskedCompliance` without the
  mask): what the mesh resolves, the organ's global (bending, thickness, support) compliance;
- ``patch_j``: the half-space (Boussinesq) displacement of point ``j``'s real pressure
  distribution, per unit force, times ``E*`` (:mod:`mjbem.bem.halfspace`): Hertz's pressure of
  radius ``a_j`` for a curved tool (sphere, capsule, ellipsoid), a flat punch for a flat one
  (box, cylinder);
- ``H(k, x)``: the half-space displacement at ``x`` of the BEM's own hat traction for a unit
  nodal force at vertex ``k`` (:func:`mjbem.bem.halfspace.hat_normal`): the near field that the
  coarse operator represents for that force. It is evaluated at the vertices ``m`` of point
  ``i``'s face and interpolated with ``i``'s barycentric weights ``w_im``, exactly as ``A0``
  interpolates its vertex displacements, so that ``A0 + dA`` swaps the coarse near field for
  the patch's and keeps everything else: for one point ``A_ii = (smooth body part) +
  patch_i(0) / E*``, independently of where on its face the point sits. Weights on held
  corners are zero (held vertices do not move), as in ``A0``;
- the difference tends to zero a few elements away (both fields tend to Boussinesq's
  ``1 / (pi r)``; the hat's second moment enters as ``(h / r)^2``): it is tapered to exactly
  zero between :data:`TAPER_START` and :data:`CUTOFF` coarse edge lengths ``h`` (a cosine,
  continuous, so a point entering the range changes ``A`` smoothly);
- ``s_ij``: the directions. The correction is the normal (Boussinesq) one,
  ``c_i c_j`` with ``c = e . n`` (``n`` the rest normal), plus the tangential (Cerruti) part
  ``(e_i . e_j - c_i c_j)`` times :func:`~mjbem.bem.halfspace.tangential_factor` (exact at the
  centre of an axisymmetric patch, an approximation off it); the normal-tangential coupling
  (``1 - 2 nu``) is left out.

Patch radius
------------
- curved tools: Hertz, ``a_j = (3 F_g R_g / (4 E*))^(1/3)`` with ``F_g`` the force of the
  patch of the geom ``g`` that touches point ``j`` (the sum over its points and those of the
  other curved geoms of its body: a probe's spherical tip and the capsule shaft above it,
  once pressed deeper than the tip's radius, press one connected patch; a patch of its own
  on the shaft's few points made the force jump by half when the shaft first touched) and
  ``R_g`` its radius
  (sphere: ``size[0]``; capsule: its radius, treated as a sphere of that radius also when it
  lies along its side, where the true contact is a line; a cylinder pressing with its side,
  likewise; ellipsoid: the mean of its semi-axes; :func:`contact_laws`), with the organ's
  own curvature where the point sits: Hertz's ``1 / R_eff = 1 / R + H`` (``H`` the coarse
  surface's mean curvature, :func:`point_curvature`; a convex organ makes the contact softer:
  the liver's dome, ``H`` about 16 /m, took 7-10 % off a 10 mm sphere's force against the
  contact FEM, :mod:`mjbem.reference.contact_fem`; ``R_eff`` is capped at :data:`MAX_CONFORMITY`
  ``R`` where the organ is concave). Because ``a`` depends on the force, the coupling
  iterates within the step (solve, update ``a``, re-solve; the fixed point contracts at
  ``<= 1/3``, :data:`MAX_ITERATIONS`, :data:`FORCE_RTOL`); a new patch starts from
  ``sqrt(R d)``, a point joining a patch in contact takes its radius, and a patch in contact
  starts from the last step's radius and keeps the step's forces once it moves by less than
  :data:`LAG_RTOL` (one solve a step while a press moves; the fixed point converges over the
  steps).
  With ``patch_j(0) = 3 / (4 a)`` a point alone obeys Hertz's law ``F = 4/3 E* sqrt(R)
  d^1.5`` on top of the body's smooth compliance. The patch is centred on the tool's apex
  (where its core is nearest the organ's fine surface, :func:`mjbem.plugin.patch_kernels.apexes`):
  one row carries the Hertz distribution of the whole patch, and the rows under it (within
  :data:`COVERED` radii, :func:`covered_rows`) are left out of the solve, since on a
  half-space that distribution already puts them on the tool's surface. Rows further out
  carry their share with a patch of the tool's size centred on themselves (each point's own
  force instead, small patches on the outer points, made them too stiff: +4 to +7 % on the
  block). (A geom touching the organ in two separate places shares one radius: not yet split
  into connected patches.)
- flat tools: Boussinesq's rigid punch with the geom's footprint (a cylinder pressing with
  its end: its radius; a box: the equal-area disc of its face across the push; the smallest
  face instead made a jaw pressing with its 20 x 4 mm side 0.56 of the rectangle's force)
  split evenly between the points it presses: radius ``a_f / sqrt(N)`` for ``N`` of its
  points in contact, force-independent.
  A jaw narrower than a coarse face presses one point, one punch of its own size; a wide punch
  is tiled by small ones, all pushed to the same depth, whose mutual (point-load) terms put the
  force on the outer ones as the rigid punch's edge does. On the block below with a 2 mm and a
  5 mm punch at 600 / 1200 / 2400 vertices: 0.99 / 0.93 / 1.03 and 1.15 / 1.02 / 1.01 of
  Boussinesq's force with the layer correction. (Each point's own tile, ``sqrt(face area /
  (3 pi))``, made a covered footprint's area depend on the mesh: 0.99 / 0.96 / 0.77 and
  1.27 / 0.91 / 1.03.)

Patch radii are floored at :data:`MIN_RADIUS_FRACTION` of the coarse edge length (a point with
zero force would otherwise have infinite compliance).

Cost: ``H`` depends only on the mesh: its table (every loadable vertex against the vertices
within :attr:`PatchCorrection.reach`, about 1 ms a vertex) is computed once per mesh and kept in
the on-disk operator cache (:func:`cached_hat_table`); a step reads it in compiled kernels
(:mod:`mjbem.plugin.patch_kernels`) that walk only the pairs within the cutoff.
"""

from __future__ import annotations

import numpy as np

from mjbem.bem import halfspace as hs
from mjbem.plugin import patch_kernels
from mjbem.constants import TINY

__all__ = ["PatchCorrection", "static_laws", "contact_laws", "ORIENTED", "END_ON_ANGLE",
           "hat_table", "cached_hat_table", "CUTOFF", "TAPER_START", "MAX_ITERATIONS",
           "FORCE_RTOL", "LAG_RTOL", "MIN_RADIUS_FRACTION", "CURVED", "FLAT", "point_curvature",
           "MAX_CONFORMITY", "covered_rows", "COVERED"]

#: The correction is exactly zero beyond this many coarse edge lengths.
CUTOFF = 2.5
#: ... and tapered (cosine) from 1 here to 0 at :data:`CUTOFF`.
TAPER_START = 1.5
#: Within-step fixed-point iterations (solve, update the patch radii, re-solve) at most.
MAX_ITERATIONS = 8
#: They stop when the forces change by less than this, relative to the largest.
FORCE_RTOL = 1.0e-4
#: ... or, for patches that were in contact at the last step (a point joining one takes its
#: radius), when the radii change by less than this (relative): the step keeps its forces and
#: the next step starts from the new radii, so a moving press runs one solve a step and the
#: fixed point converges over the steps (a held press to FORCE_RTOL within a few steps; the
#: radius lags a moving press by about one step's change, 0.1-0.3 % of the force).
LAG_RTOL = 3.0e-3
#: Patch radii are at least this fraction of the coarse edge length.
MIN_RADIUS_FRACTION = 0.02
#: A curved patch's other rows within this many patch radii of its apex row are the apex's
#: (:func:`covered_rows`).
COVERED = 1.5

#: A concave organ surface (``H < 0``) raises a curved tool's effective radius at most this
#: many times (a conforming contact is not Hertzian).
MAX_CONFORMITY = 4.0

#: Patch kinds per point.
CURVED, FLAT = 0, 1

_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 2, 3, 4, 5, 6   # mujoco.mjtGeom values


#: The geom types whose patch law depends on the way they push (:func:`contact_laws`).
ORIENTED = (_CYLINDER, _BOX)

#: A cylinder presses with its flat end (a punch) when its axis is within this angle (deg) of
#: the push, else with its side (curved, of its radius).
END_ON_ANGLE = 45.0


def static_laws(kinds, sizes):
    """Per geom: (kind, radius) of its patch law where it does not depend on the push: curved
    (:data:`CURVED`, the radius of curvature) for all, a sphere's radius, a capsule's (as a
    sphere also along its side), an ellipsoid's mean semi-axis, a cylinder's radius (its side).
    The geoms of :data:`ORIENTED` types take :func:`contact_laws` per contact instead."""
    t = np.asarray(kinds, dtype=np.int64)
    s = np.asarray(sizes, dtype=float).reshape(-1, 3)
    radius = s[:, 0].copy()
    ell = t == _ELLIPSOID
    if ell.any():
        radius[ell] = s[ell].mean(axis=1)
    return np.full(len(t), CURVED, np.int64), radius


def point_curvature(vertices, faces, points):
    """The organ's mean curvature at contact ``points`` (1/m, convex positive): the coarse
    mesh's vertex curvature (:func:`mjbem.surfaces.quality.mean_curvature`) averaged over each
    vertex's one-ring (the discrete curvature of a mesh made from a segmentation is noisy from
    vertex to vertex: 3-26 /m around the liver's dome), read with the points' barycentric
    weights."""
    from mjbem.surfaces.quality import face_normals, mean_curvature

    v, f = np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)
    h = mean_curvature(v, f)
    _, area = face_normals(v, f)
    # the one-ring mean: each face's mean corner curvature, area-weighted, back to its corners
    face_h = h[f].mean(axis=1) * area
    total, weight = np.zeros(len(v)), np.zeros(len(v))
    np.add.at(total, f.ravel(), np.repeat(face_h, 3))
    np.add.at(weight, f.ravel(), np.repeat(area, 3))
    ring = total / np.maximum(weight, TINY)
    return np.einsum("pk,pk->p", points.weights, ring[points.corners])


def covered_rows(positions, apex_rows, slot, kind):
    """The rows of a curved patch that its apex row's Hertz pressure covers.

    The apex row (:func:`mjbem.plugin.patch_kernels.apexes`) carries one Hertz distribution
    of the patch's radius ``a`` centred where the tool's core is nearest the organ: on a
    half-space that is the exact answer, and the other rows under it already sit on the
    tool's surface. Left in the solve, a row a few millimetres off the apex took a share of
    the force with a patch of radius ``a`` centred on itself, which spreads the pressure wider
    than the tool's and stiffens the press: 10 mm sphere at the liver's dome, 2-3 mm deep, on
    remeshed surfaces of 1181-2349 vertices 1.11-1.29 of the contact FEM (0.98-0.99 without
    those rows), and rows just outside the disc, where Hertz's gap opens as ``(r - a)^1.5``,
    pressed for the smallest modelling error (hence :data:`COVERED` = 1.5 radii). Rows
    further out keep their own patches: a second place the tool touches.

    Parameters
    ----------
    positions : (c, 3) float or None
        The rows' rest positions (m; the apex rows' seated), None when no row is an apex.
    apex_rows : (s,) int or None
        The apex row of each body slot (-1: none).
    slot : (c,) int
        The body slot of each row's geom.
    kind : (c,) int
        Each row's patch kind (:data:`CURVED`, :data:`FLAT`).

    Returns
    -------
    owner : (c,) int or None
        The apex row covering each row (-1: none); None when no row is an apex.
    distance : (c,) float or None
        Each row's distance to it (m); the caller leaves out those within :data:`COVERED`
        patch radii.
    """
    if positions is None or apex_rows is None:
        return None, None
    owner = np.where(np.asarray(kind) == CURVED, np.asarray(apex_rows)[slot], -1)
    owner[owner == np.arange(len(owner))] = -1
    distance = np.linalg.norm(positions - positions[np.maximum(owner, 0)], axis=1)
    return owner, np.where(owner >= 0, distance, np.inf)


def contact_laws(kinds, sizes, mats, directions):
    """Per contact row: (kind, radius) of its patch law, from its geom and the direction it
    pushes the tissue, ``directions (c, 3)`` (the geom's frame ``mats (c, 3, 3)``, organ frame
    like the directions). Curved (:data:`CURVED`, the radius of curvature): as
    :func:`static_laws`, and a cylinder pressing with its side. Flat (:data:`FLAT`, the
    footprint's equal-area radius): a box's face across the push (the face whose normal is
    nearest the push: a jaw pressing with its 20 x 4 mm side is a 5 mm punch, with its
    4 x 1.5 mm tip a 1.4 mm one), a cylinder's end when its axis is within
    :data:`END_ON_ANGLE` of the push.

    Parameters
    ----------
    kinds : (c,) int
        MuJoCo geom types of the rows' geoms.
    sizes : (c, 3) float
    mats : (c, 3, 3) float
    directions : (c, 3) float

    Returns
    -------
    kind : (c,) int
    radius : (c,) float (m)
    """
    t = np.asarray(kinds, dtype=np.int64)
    s = np.asarray(sizes, dtype=float).reshape(-1, 3)
    kind, radius = static_laws(t, s)
    flat = np.flatnonzero(np.isin(t, ORIENTED))
    if not flat.size:
        return kind, radius
    # the push in the geom's frame, |R^T e|, for the flat-capable rows only
    R = np.asarray(mats, dtype=float).reshape(-1, 3, 3)[flat]
    e = np.asarray(directions, dtype=float).reshape(-1, 3)[flat]
    local = np.abs(np.matmul(e[:, None, :], R)[:, 0, :])
    cyl = t[flat] == _CYLINDER
    end_on = cyl & (local[:, 2] >= np.cos(np.radians(END_ON_ANGLE)))
    kind[flat[end_on]] = FLAT
    box = ~cyl
    if box.any():
        axis = np.argmax(local[box], axis=1)                  # the face across the push
        other = np.arange(3)[None, :] != axis[:, None]
        half = s[flat[box]][other].reshape(-1, 2)
        kind[flat[box]] = FLAT
        radius[flat[box]] = np.sqrt(4.0 * half[:, 0] * half[:, 1] / np.pi)
    return kind, radius


class PatchCorrection:
    """``dA`` between active contact points, for one organ's coarse mesh and material.

    Parameters
    ----------
    vertices : (n, 3) float
        Coarse vertices (m).
    faces : (f, 3) int
    points : mjbem.plugin.points.ContactPoints
        The contact points (rest positions, normals, corners, weights).
    weights : (p, 3) float
        The points' barycentric weights with held corners zeroed (as the coarse operator uses
        them; :class:`~mjbem.plugin.compliance.MaskedCompliance`).
    young_modulus, poisson_ratio : float
    cache : bool
        Keep the hat table (:func:`hat_table`) in the on-disk operator cache
        (:mod:`mjbem.bem.cache`).
    """

    def __init__(self, vertices, faces, points, weights, young_modulus, poisson_ratio, cache=True):
        self.vertices = np.ascontiguousarray(vertices, dtype=float)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.points = points
        self.weights = np.ascontiguousarray(weights, dtype=float)
        nu = float(poisson_ratio)
        self.poisson_ratio = nu
        self.young_modulus = float(young_modulus)
        self.e_star = self.young_modulus / (1.0 - nu * nu)
        self.tangential = hs.tangential_factor(nu)
        v, f = self.vertices, self.faces
        edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
        #: mean coarse edge length (m): the scale of the cutoff
        self.edge = float(edges.mean())
        self.min_radius = MIN_RADIUS_FRACTION * self.edge
        #: (m) how far from a vertex its row of ``H`` reaches: the pairs' cutoff plus the two
        #: points' faces
        self.reach = (CUTOFF + 2.5) * self.edge
        self._corners = np.ascontiguousarray(points.corners, dtype=np.int64)
        self._rest = np.ascontiguousarray(points.rest, dtype=float)
        self._normals = np.ascontiguousarray(points.normals, dtype=float)
        #: the organ's mean curvature at each contact point (1/m, :func:`point_curvature`)
        self.curvature = point_curvature(v, f, points)
        loaded = np.unique(self._corners[self.weights > 0])
        #: the hat table ``H(k, x_m)`` (CSR rows ``k``: ``indptr, indices, values``) of every
        #: vertex a contact point can load (:func:`hat_table`), computed once per mesh
        self.table = cached_hat_table(self.vertices, self.faces, loaded, self.reach, cache)

    # ------------------------------------------------------------------------------------------

    def effective_tool(self, kind, tool, ids):
        """The curved rows' tool radius with the organ's curvature at their points ``ids``:
        ``1 / (1 / R + H)``, at most :data:`MAX_CONFORMITY` ``R``; flat rows as they are."""
        tool = np.asarray(tool, dtype=float)
        inverse = np.maximum(1.0 / tool + self.curvature[ids], 1.0 / (MAX_CONFORMITY * tool))
        return np.where(np.asarray(kind) == CURVED, 1.0 / inverse, tool)

    def initial_radius(self, kind, tool, depth, sharing=None):
        """Patch radii for points entering contact: ``sqrt(R d)`` (curved), the punch's
        (flat, its footprint split between ``sharing`` points as in :meth:`next_radii`)."""
        kind, tool, depth = np.asarray(kind), np.asarray(tool, float), np.asarray(depth, float)
        share = 1.0 if sharing is None else np.sqrt(np.maximum(np.asarray(sharing, float), 1.0))
        return np.where(kind == CURVED, np.sqrt(tool * np.maximum(depth, 0.0)), tool / share)

    def next_radii(self, z, group, kind, tool, radius, history, iteration):
        """The patch radii (m) for the next solve of a step's fixed point from this solve's
        contact forces ``z`` (N): Hertz's ``(3 F R / (4 E*))^(1/3)`` of its patch's force
        (curved), the footprint's radius over ``sqrt(N)`` for ``N`` of its patch's points in
        contact (flat: the footprint's area split evenly between them), floored at
        :attr:`min_radius`; and the largest relative change against ``radius``
        (:func:`mjbem.plugin.patch_kernels.radii`, which keeps the secant's ``history``)."""
        return patch_kernels.radii(z, group, kind, tool, radius, history, int(iteration),
                                   self.e_star, self.min_radius)

    def prepare(self, points, directions, positions=None) -> "_Pairs":
        """What ``dA`` needs of a constraint set besides the patch radii: the points' distances,
        the coarse near field (the hat fields of ``j``'s corners at ``i``'s corners), the
        directions' factor and the taper (:func:`mjbem.plugin.patch_kernels.pairs`; reused
        while the set is unchanged); ``positions``: the rows' rest positions where they are not
        their points' (an apex row)."""
        points = np.ascontiguousarray(points, dtype=np.int64)
        e = np.ascontiguousarray(directions, dtype=float).reshape(len(points), 3)
        if positions is None:
            r, factor, coarse = patch_kernels.pairs(
                points, e, self._rest, self._normals, self._corners, self.weights, *self.table,
                self.edge, CUTOFF, TAPER_START, self.tangential, self.e_star)
        else:  # the rows at ``positions (c, 3)`` (a patch's apex row, patch_kernels.apexes)
            r, factor, coarse = patch_kernels.pairs(
                np.arange(len(points)), e, np.ascontiguousarray(positions, dtype=float),
                self._normals[points], self._corners[points], self.weights[points], *self.table,
                self.edge, CUTOFF, TAPER_START, self.tangential, self.e_star)
        return _Pairs(r, factor, coarse)

    def corrected(self, A0, kind, radius, pairs) -> np.ndarray:
        """``A0 + dA``: the capacitance matrix ``A0`` (its leading ``c x c`` block the contact
        constraints of ``pairs``) with the correction for patch kinds ``kind (c,)`` and radii
        ``radius (c,)`` (m) added (:func:`mjbem.plugin.patch_kernels.corrected`)."""
        return patch_kernels.corrected(A0, pairs.r, pairs.factor, pairs.coarse, kind, radius)

    def matrix(self, points, directions, kind, radius, pairs=None):
        """``dA (c, c)`` (m/N) between constraints on ``points`` along ``directions`` with
        patch radii ``radius`` (m) and patch kinds ``kind`` (:data:`CURVED`: Hertz,
        :data:`FLAT`: punch). Column ``j`` is the correction to the displacements per unit
        force at constraint ``j``. ``pairs``: :meth:`prepare`'s answer for these points and
        directions (computed when not given)."""
        c = len(points)
        if c == 0:
            return np.zeros((0, 0))
        if pairs is None:
            pairs = self.prepare(points, directions)
        return self.corrected(np.zeros((c, c)), kind, radius, pairs)


def hat_table(vertices, faces, loaded, reach):
    """``H(k, x_m)`` (:func:`mjbem.bem.halfspace.hat_normal`, 1/m) for every vertex ``k`` of
    ``loaded`` and every vertex ``m`` within ``reach`` (m) of it, as CSR rows over all
    vertices (the rows of vertices not in ``loaded`` empty; each row's columns sorted).
    Compiled (:func:`mjbem.plugin.patch_kernels.hat_rows`, the quadrature of
    :func:`mjbem.bem.halfspace.hat_normal`): under a second for the liver's 1200 vertices.

    Returns
    -------
    indptr : (n + 1,) int64
    indices : (nnz,) int64
    values : (nnz,) float
    """
    from scipy.spatial import cKDTree

    v = np.ascontiguousarray(vertices, dtype=float)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    n = len(v)
    loaded = np.ascontiguousarray(loaded, dtype=np.int64)
    order = np.argsort(f.ravel(), kind="stable")
    star_ptr = np.r_[0, np.cumsum(np.bincount(f.ravel(), minlength=n))].astype(np.int64)
    star_faces = np.ascontiguousarray(order // 3, dtype=np.int64)
    near = cKDTree(v).query_ball_point(v[loaded], reach)
    rows = [np.sort(np.asarray(r, dtype=np.int64)) for r in near]
    near_ptr = np.r_[0, np.cumsum([len(r) for r in rows])].astype(np.int64)
    near_idx = np.concatenate(rows) if rows else np.zeros(0, np.int64)
    vals = patch_kernels.hat_rows(v, f, star_ptr, star_faces, loaded, near_ptr, near_idx,
                                  _GX, _GW, TINY)
    # CSR over all vertices: loaded vertex k's row, the others empty
    counts = np.zeros(n, np.int64)
    counts[loaded] = np.diff(near_ptr)
    indptr = np.r_[0, np.cumsum(counts)].astype(np.int64)
    indices = np.zeros(len(near_idx), np.int64)
    values = np.zeros(len(near_idx))
    for r, k in enumerate(loaded):
        indices[indptr[k]:indptr[k + 1]] = near_idx[near_ptr[r]:near_ptr[r + 1]]
        values[indptr[k]:indptr[k + 1]] = vals[near_ptr[r]:near_ptr[r + 1]]
    return indptr, indices, values


#: Version of :func:`hat_table`'s method, part of its cache key.
HAT_TABLE_VERSION = 1


def cached_hat_table(vertices, faces, loaded, reach, cache=True):
    """:func:`hat_table` from the on-disk cache (:mod:`mjbem.bem.cache`), or computed and
    stored (``cache`` False: computed)."""
    if not cache:
        return hat_table(vertices, faces, loaded, reach)
    from mjbem.bem import cache as disk

    key = disk.cache_key("hat table", HAT_TABLE_VERSION, vertices, faces,
                         np.asarray(loaded, dtype=np.int64), float(reach))
    names = ("indptr", "indices", "values")
    hit = disk.load(key)
    if hit is not None and all(k in hit[0] for k in names):
        return tuple(np.ascontiguousarray(hit[0][k]) for k in names)
    table = hat_table(vertices, faces, loaded, reach)
    disk.store(key, dict(zip(names, table)), {"kind": "hat table", "vertices": len(vertices)})
    return table


_GAUSS = np.polynomial.legendre.leggauss(8)
_GX = 0.5 * (_GAUSS[0] + 1.0)
_GW = 0.5 * _GAUSS[1]


class _Pairs:
    """:meth:`PatchCorrection.prepare`'s answer."""

    __slots__ = ("r", "factor", "coarse")

    def __init__(self, r, factor, coarse):
        self.r, self.factor, self.coarse = r, factor, coarse
