"""The sub-element contact correction: the compliance between contact points at the scale of the
instrument's real contact patch (``contact="patch"``, opt-in; issue 11).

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
  whole geom ``g`` that touches point ``j`` (the sum over its points) and ``R_g`` its radius
  (sphere: ``size[0]``; capsule: its radius, treated as a sphere of that radius also when it
  lies along its side, where the true contact is a line; ellipsoid: the mean of its
  semi-axes). The organ's own curvature is neglected (``1/R_eff = 1/R``). Because ``a``
  depends on the force, the coupling iterates within the step (solve, update ``a``, re-solve;
  the fixed point contracts at ``<= 1/3``, :data:`MAX_ITERATIONS`, :data:`FORCE_RTOL`); a new
  contact starts from ``sqrt(R d)``, a held one from the last step's radius (one iteration).
  With ``patch_j(0) = 3 / (4 a)`` a point alone obeys Hertz's law ``F = 4/3 E* sqrt(R)
  d^1.5`` on top of the body's smooth compliance. Every point of the geom carries a share of
  one Hertz patch of the tool's size, centred on itself: when a wide patch covers several
  points, their shares add up to (nearly) one Hertz distribution. Each point's own force
  instead (small patches on the outer points) made the outer points too stiff: +4 to +7 %
  on the block whenever a patch covered several points, and a 7 % spread over resolutions,
  against under 2.5 % and 0.5 % with the geom's force. (A geom touching the organ in two
  separate places shares one radius: not yet split into connected patches.)
- flat tools (box, cylinder): Boussinesq's rigid punch with the radius of the point's own
  tile (``sqrt(face area / (3 pi))``: about three contact points per coarse face), capped by
  the geom's footprint (cylinder: its radius; box: the equal-area disc of its smallest face),
  force-independent: a face wider than a tile is left to the points it covers, each a small
  punch; a jaw narrower than a tile is one punch of its own size.

Patch radii are floored at :data:`MIN_RADIUS_FRACTION` of the coarse edge length (a point with
zero force would otherwise have infinite compliance).

Cost: ``H`` depends only on the mesh; it is evaluated lazily per (vertex, vertex) pair and
memoized (:class:`PatchCorrection`), so a contact pays for its table once; ``dA`` itself is a
few small NumPy arrays per iteration.
"""

from __future__ import annotations

import numpy as np

from mjbem.bem import halfspace as hs
from mjbem.constants import TINY

__all__ = ["PatchCorrection", "hat_row", "CUTOFF", "TAPER_START", "MAX_ITERATIONS", "FORCE_RTOL",
           "MIN_RADIUS_FRACTION", "CURVED", "FLAT", "tool_radii"]

#: The correction is exactly zero beyond this many coarse edge lengths.
CUTOFF = 2.5
#: ... and tapered (cosine) from 1 here to 0 at :data:`CUTOFF`.
TAPER_START = 1.5
#: Within-step fixed-point iterations (solve, update the patch radii, re-solve) at most.
MAX_ITERATIONS = 8
#: They stop when the forces change by less than this, relative to the largest.
FORCE_RTOL = 1.0e-4
#: Patch radii are at least this fraction of the coarse edge length.
MIN_RADIUS_FRACTION = 0.02

#: Patch kinds per point.
CURVED, FLAT = 0, 1

_SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX = 2, 3, 4, 5, 6   # mujoco.mjtGeom values


def tool_radii(geom_type, geom_size):
    """Per geom: (kind, radius) of its patch law. Curved (:data:`CURVED`, the radius of
    curvature ``R``): sphere ``size[0]``, capsule ``size[0]`` (as a sphere), ellipsoid the mean
    semi-axis; flat (:data:`FLAT`, the footprint radius): cylinder ``size[0]``, box the
    equal-area disc of its smallest face.

    Parameters
    ----------
    geom_type : (g,) int
        MuJoCo geom types.
    geom_size : (g, 3) float

    Returns
    -------
    kind : (g,) int
    radius : (g,) float (m)
    """
    t = np.asarray(geom_type, dtype=np.int64)
    s = np.asarray(geom_size, dtype=float).reshape(-1, 3)
    kind = np.full(len(t), CURVED, np.int64)
    radius = s[:, 0].copy()
    ell = t == _ELLIPSOID
    radius[ell] = s[ell].mean(axis=1)
    kind[(t == _CYLINDER) | (t == _BOX)] = FLAT
    box = t == _BOX
    if box.any():
        sb = np.sort(s[box], axis=1)
        radius[box] = np.sqrt(4.0 * sb[:, 0] * sb[:, 1] / np.pi)
    if np.any(~(radius > 0)):
        raise ValueError(f"geom sizes must be > 0; got {s!r}")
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
    """

    def __init__(self, vertices, faces, points, weights, young_modulus, poisson_ratio):
        self.vertices = np.ascontiguousarray(vertices, dtype=float)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        self.points = points
        self.weights = np.asarray(weights, dtype=float)
        nu = float(poisson_ratio)
        self.poisson_ratio = nu
        self.young_modulus = float(young_modulus)
        self.e_star = self.young_modulus / (1.0 - nu * nu)
        self.tangential = hs.tangential_factor(nu)
        v, f = self.vertices, self.faces
        edges = np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2)
        #: mean coarse edge length (m): the scale of the cutoff
        self.edge = float(edges.mean())
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        face_of = self._point_faces()
        #: (p,) the radius of each point's tile (m): about three points per coarse face
        self.tile = np.sqrt(area[face_of] / (3.0 * np.pi))
        self.min_radius = MIN_RADIUS_FRACTION * self.edge
        self._hat = {}                      # k -> (m sorted, H(k, x_m)), memoized per vertex
        #: (m) how far from a vertex its row of ``H`` is computed: the pairs' cutoff plus the
        #: two points' faces
        self.reach = (CUTOFF + 2.5) * self.edge
        self._tree = None
        self._stars = None
        #: rows of ``H`` computed so far
        self.hat_evaluations = 0

    def _point_faces(self):
        """The coarse face of each contact point (its corners, as a sorted triple)."""
        key = {tuple(sorted(t)): i for i, t in enumerate(self.faces.tolist())}
        corners = np.sort(np.asarray(self.points.corners), axis=1).tolist()
        return np.asarray([key.get(tuple(c), 0) for c in corners], dtype=np.int64)

    # ------------------------------------------------------------------------------------------

    def hat(self, k: int, m: int) -> float:
        """``H(k, x_m)``: ``E* u_z / F`` (1/m) at vertex ``m`` of the hat traction of a unit
        nodal force at vertex ``k``, on a half-space; vertex ``k``'s row (every vertex within
        :attr:`reach`) is computed at its first use (:func:`hat_row`) and memoized."""
        idx, vals = self._row(k)
        at = int(np.searchsorted(idx, m))
        if at < len(idx) and idx[at] == m:
            return float(vals[at])
        # beyond the reach: the correction is zero there anyway
        return float(hs.hat_normal(self.vertices, self.faces, k, self.vertices[m]))

    def precompute(self, vertices=None) -> None:
        """Compute the rows of ``H`` of ``vertices`` (default: all free ones) now, instead of at
        their first contact (about 1 ms a vertex)."""
        if vertices is None:
            vertices = np.unique(np.asarray(self.points.corners)[(self.weights > 0)])
        for k in np.asarray(vertices, dtype=np.int64):
            if int(k) not in self._hat:
                self._row(int(k))

    def _row(self, k: int):
        """Vertex ``k``'s row of ``H``: (sorted vertex indices within :attr:`reach`, values)."""
        row = self._hat.get(k)
        if row is not None:
            return row
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.vertices)
            self._stars = _stars(self.faces, len(self.vertices))
        near = np.sort(np.asarray(self._tree.query_ball_point(self.vertices[k], self.reach),
                                  dtype=np.int64))
        row = (near, hat_row(self.vertices, self.faces, self._stars[k], k, self.vertices[near]))
        self._hat[k] = row
        self.hat_evaluations += 1
        return row

    def initial_radius(self, kind, tool, depth):
        """Patch radii for points entering contact: ``sqrt(R d)`` (curved), the punch's
        (flat)."""
        kind, tool, depth = np.asarray(kind), np.asarray(tool, float), np.asarray(depth, float)
        return np.where(kind == CURVED, np.sqrt(tool * np.maximum(depth, 0.0)), tool)

    def radius(self, points, kind, tool, force):
        """Patch radii (m) of ``points`` for their forces ``force`` (N, along the constraint):
        Hertz's ``(3 F R / (4 E*))^(1/3)`` (curved), the punch's ``min(footprint, tile)``
        (flat); floored at :attr:`min_radius`."""
        points = np.asarray(points, dtype=np.int64)
        kind = np.asarray(kind)
        tool = np.asarray(tool, dtype=float)
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        hertz = np.cbrt(3.0 * f * tool / (4.0 * self.e_star))
        a = np.where(kind == CURVED, hertz, np.minimum(tool, self.tile[points]))
        return np.maximum(a, self.min_radius)

    def prepare(self, points, directions) -> "_Pairs":
        """What ``dA`` needs of a constraint set besides the patch radii: the points' distances,
        the coarse near field (the hat fields of ``j``'s corners at ``i``'s corners), the
        directions' factor and the taper (reused while the set is unchanged)."""
        points = np.asarray(points, dtype=np.int64)
        c = len(points)
        e = np.asarray(directions, dtype=float).reshape(c, 3)
        x = self.points.rest[points]
        r = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
        near = r < CUTOFF * self.edge
        corners = np.asarray(self.points.corners)[points]
        w = self.weights[points]
        # vertex level: W (c, v) onto the touched corners, Hv[m, k] = H(k, x_m) for corners
        # within reach of each other (the pairs' cutoff plus the two faces)
        verts, slot = np.unique(corners, return_inverse=True)
        slot = slot.reshape(c, 3)
        W = np.zeros((c, len(verts)))
        np.add.at(W, (np.repeat(np.arange(c), 3), slot.ravel()), w.ravel())
        xv = self.vertices[verts]
        reach = np.linalg.norm(xv[:, None, :] - xv[None, :, :], axis=2) < (CUTOFF + 2.5) * self.edge
        used = W.any(axis=0)
        Hv = np.zeros((len(verts), len(verts)))
        for col in np.flatnonzero(used):
            idx, vals = self._row(int(verts[col]))
            at = np.minimum(np.searchsorted(idx, verts), len(idx) - 1)
            hit = (idx[at] == verts) & reach[:, col] & used
            Hv[hit, col] = vals[at[hit]]
        coarse = W @ Hv @ W.T
        held = ~(w > 0).any(axis=1)
        t = (r / self.edge - TAPER_START) / (CUTOFF - TAPER_START)
        taper = np.where(near, 0.5 * (1.0 + np.cos(np.pi * np.clip(t, 0.0, 1.0))), 0.0)
        taper[held, :] = 0.0
        taper[:, held] = 0.0
        cn = np.einsum("ij,ij->i", e, self.points.normals[points])
        nn = np.outer(cn, cn)
        factor = (nn + self.tangential * (e @ e.T - nn)) * taper / self.e_star
        return _Pairs(r, factor, coarse)

    def matrix(self, points, directions, kind, radius, pairs=None):
        """``dA (c, c)`` (m/N) between constraints on ``points`` along ``directions`` with
        patch radii ``radius`` (m) and patch kinds ``kind`` (:data:`CURVED`: Hertz,
        :data:`FLAT`: punch). Column ``j`` is the correction to the displacements per unit
        force at constraint ``j``. ``pairs``: :meth:`prepare`'s answer for these points and
        directions (computed when not given)."""
        if len(points) == 0:
            return np.zeros((0, 0))
        if pairs is None:
            pairs = self.prepare(points, directions)
        kind = np.asarray(kind)
        radius = np.asarray(radius, dtype=float)
        curved = kind == CURVED
        patch = _hertz(pairs.r, radius)
        if not curved.all():
            a = np.broadcast_to(radius[None, :], pairs.r.shape)
            patch = np.where(curved[None, :], patch, hs.punch_normal(pairs.r, a))
        return pairs.factor * (patch - pairs.coarse)


def _hertz(r, a):
    """:func:`mjbem.bem.halfspace.hertz_normal` for distances ``r (c, c)`` and column radii
    ``a (c,)`` (> 0), unchecked: the per-iteration path."""
    a = a[None, :]
    q = np.minimum(r / a, 1.0)                       # r <= a: inside
    inside = 3.0 * (2.0 - q * q) / (8.0 * a)
    s = np.maximum(r / a, 1.0)                       # r >= a: outside, s = r / a
    outside = 3.0 / (4.0 * np.pi * a) * ((2.0 - s * s) * np.arcsin(1.0 / s) + np.sqrt(s * s - 1.0))
    return np.where(r <= a, inside, outside)


def _stars(faces, n):
    """Per vertex, its faces (a list of arrays)."""
    order = np.argsort(faces.ravel(), kind="stable")
    counts = np.bincount(faces.ravel(), minlength=n)
    return np.split(order // 3, np.cumsum(counts)[:-1])


_GAUSS = np.polynomial.legendre.leggauss(8)
_GX = 0.5 * (_GAUSS[0] + 1.0)
_GW = 0.5 * _GAUSS[1]
_U, _V = np.meshgrid(_GX, _GX, indexing="ij")
_W = np.outer(_GW, _GW)


def hat_row(vertices, faces, star, vertex: int, x) -> np.ndarray:
    """:func:`mjbem.bem.halfspace.hat_normal` of ``vertex`` at many points ``x (m, 3)`` at once
    (the same quadrature: each star triangle cut into three at ``x``'s projection, 8 x 8 Duffy
    points each), ``star`` the vertex's faces. Returns ``(m,)`` (1/m)."""
    v = np.asarray(vertices, dtype=float)
    x = np.asarray(x, dtype=float).reshape(-1, 3)
    integral = np.zeros(len(x))
    area = 0.0
    u = _U[None]
    for face in star:
        fv = faces[face]
        tri = v[fv]
        corner = int(np.flatnonzero(fv == vertex)[0])
        p0, p1, p2 = tri
        nrm = np.cross(p1 - p0, p2 - p0)
        twice = np.linalg.norm(nrm)
        nrm = nrm / max(twice, TINY)
        area += twice / 6.0
        h = (x - p0) @ nrm                                            # (m,)
        apex = x - h[:, None] * nrm
        ha, hb = tri[(corner + 1) % 3], tri[(corner + 2) % 3]
        hcross = np.cross(nrm, hb - ha)            # phi(xi) = hcross . (xi - ha) / twice
        for b, c in ((p1, p2), (p2, p0), (p0, p1)):
            signed = np.cross(b - apex, c - apex) @ nrm                # (m,)
            ok = np.abs(signed) > 1e-14 * twice
            d = (b - apex)[:, None, None, :] + _V[None, :, :, None] * (c - b)   # (m, 8, 8, 3)
            dd = np.einsum("mijk,mijk->mij", d, d)
            dist = np.sqrt(u * u * dd + (h * h)[:, None, None])
            xi_a = (apex - ha)[:, None, None, :] + u[..., None] * d
            phi = (xi_a @ hcross) / twice
            with np.errstate(invalid="ignore", divide="ignore"):
                integrand = np.where(dist > TINY, phi * u * signed[:, None, None] / dist,
                                     phi * np.abs(signed)[:, None, None] / np.maximum(np.sqrt(dd), TINY))
            integral += np.where(ok, np.einsum("ij,mij->m", _W, integrand), 0.0)
    return integral / (np.pi * area)


class _Pairs:
    """:meth:`PatchCorrection.prepare`'s answer."""

    __slots__ = ("r", "factor", "coarse")

    def __init__(self, r, factor, coarse):
        self.r, self.factor, self.coarse = r, factor, coarse
