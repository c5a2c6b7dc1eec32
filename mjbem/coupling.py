"""Coupling an organ to MuJoCo instruments: contacts in, deformed surface and forces out.

Why not MuJoCo's own contacts
-----------------------------
The explicit loop *MuJoCo contact force -> BEM displacement -> move the surface -> new contact
force* is a feedback loop through the organ's spring layer. With a contact stiffness ``K_c``
(MuJoCo's, mass-normalized and soft) in series with the organ's compliance ``c`` at the contact,
the surface particle obeys ``x'' + d x' + k (1 + G) x = k G x_tool`` with ``G = K_c c``: the
static force is ``x_tool / (c + 1 / K_c)`` (3 % accuracy needs ``G > 33``) while the damping
ratio falls as ``zeta / sqrt(1 + G)`` (0.47 -> 0.08): accurate contacts ring, damped contacts
sink into the contact. Measured (``mjbem.bench.plugin.explicit_loop_press``: a 65 g probe on a
position servo pressed 3 mm into a 100 kPa organ at 2 ms steps): the explicit loop overshoots
by ~100 % and still rings at ~40 % peak-to-peak after 1 s; the contact below: 0.2 % and 0.

Prescribed-displacement contact (ArtDefo capacitance)
-----------------------------------------------------
The plugin resolves instrument contacts itself, on the organ's elastic target shape, and hands
MuJoCo only the result:

- contact points are the coarse vertices, edge midpoints and face centroids (about 6 per
  vertex, so that a 4 mm jaw on a 7 mm mesh still finds points); each carries its coarse face
  corners and barycentric weights;
- a point near an instrument geom gets a direction ``m`` towards it: minus the geom's outward
  normal at the point closest to the point's target, at the geom's *last* pose, frozen while the
  point stays in contact (the problem is then linear while a press is held, and a geom that
  crossed the point in one step still pushes it the way it came: no tunnelling at 1 m/s);
- along the line ``rest + s m`` the geom occupies ``[lo, hi]``: the point's displacement along
  ``-m`` must reach ``-lo`` (small-deformation contact, linear in the displacements), with a
  force ``lambda >= 0`` along ``-m`` (frictionless, never adhesive);
- displacements are linear in the forces through ``C = B Xi M B^T`` (barycentric map, BEM
  compliance, pressure mask: exactly the organ's own operator, :class:`MaskedCompliance`), so
  the touched points solve a small complementarity problem ``A z >= rhs, z >= 0`` with
  ``A_ij = e_i^T C[p_i, p_j] e_j``, by an active set (projected Gauss-Seidel when nearly
  dependent points make the pivots cycle), :func:`solve_contacts`;
- grasping: when both jaws of a grasper press tissue, the coarse vertices under them are held
  rigidly in the grasper's frame (bilateral rows of the same solve) and the jaws stop where they
  took the tissue; opening the jaws lets go, and the organ recovers with its viscosity;
- the forces are the BEM's own answer for the indentation, with no contact softness in series:
  a mocap instrument pressed to a depth feels the BEM force at any timestep and modulus, and
  nothing oscillates (nothing feeds back through the spring layer). The particles follow the
  targets with their viscosity; the contact particles are placed on the instrument.

Instruments with degrees of freedom (a jaw on a slide, a probe on a servo) get the force through
``xfrc_applied`` in linearly implicit form: with the stiffness ``K = -dW/dq`` of the active set
(6 x 6 per body, force and torque) and the inverse inertia ``A = J M^-1 J^T`` of the bodies,
``W_applied = (I + dt^2 K A)^-1 (W - dt K (v + dt a_other))`` (:func:`implicit_forces`):
backward Euler on the contact, stable for any stiffness and step, exactly ``W`` at rest.

Limits: the contact is small-deformation (lines from the rest points); a thin instrument
pushed many radii deep can slip off a point's line (tissue then closes over it, as a puncture).
Instruments touching the organ from inside it (started inside, teleported in) are reported in
:attr:`OrganCoupling.inside` and exert no force until they are out.

Data flow of :meth:`OrganCoupling.step` (top to bottom, once per MuJoCo step)::

    instrument geoms at their current pose (organ frame)        data.geom_xpos / geom_xmat
      -> candidate points: broadphase on the coarse targets, directions, line intervals
      -> grasp bookkeeping (capture when both jaws press, release when they open)
      -> capacitance solve on the touched points               active set, A small and dense
      -> forces on the organ -> Organ.apply_forces -> Organ.step(dt): mask, BEM, springs
      -> contact particles placed on the instruments (viscous lag elsewhere)
      -> forces on the instruments -> force sensors, xfrc_applied (linearly implicit)
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

__all__ = [
    "line_interval",
    "outward_normal",
    "ContactPoints",
    "MaskedCompliance",
    "ContactSolution",
    "solve_contacts",
    "implicit_forces",
    "Instrument",
    "OrganCoupling",
    "CONTACT_MARGIN",
    "ONSET_TOLERANCE",
    "SUPPORTED_GEOMS",
]

# --------------------------------------------------------------------------------------------
# tolerances, in one place
# --------------------------------------------------------------------------------------------

#: Points within this distance (m) of an instrument geom's bounding sphere are candidates, and a
#: candidate whose instrument surface lies less than this above it enters the complementarity
#: problem (it may be pulled into contact by its neighbours' indentation).
CONTACT_MARGIN = 2.0e-3
#: A geom that was not touching the organ and is suddenly deeper than the distance it moved
#: since the last step plus this (m) started inside the organ (or was teleported): it is
#: reported and exerts no force until it is out again.
ONSET_TOLERANCE = 1.0e-3
#: Active-set solves stop after this many changes of the active set.
MAX_ACTIVE_SET_ITERATIONS = 30
#: Sweeps of the projected Gauss-Seidel fallback of the active set.
PGS_SWEEPS = 2000
#: Relative singular-value cutoff of the capacitance solves (see ``_solve``).
RANK_RTOL = 1.0e-4
#: The first active-set iterations change every violating constraint at once.
BLOCK_ITERATIONS = 8
#: Complementarity tolerance relative to the largest required indentation.
COMPLEMENTARITY_RTOL = 1.0e-9
#: Tikhonov regularization of the capacitance matrix, relative to its mean diagonal: makes the
#: solve well posed when points are (nearly) dependent, e.g. several particles on one face.
REGULARIZATION = 1.0e-9
#: A point whose compliance is below this fraction of the organ's median point compliance is
#: held (it sits on the fixed region): it cannot be displaced and takes no contact.
HELD_COMPLIANCE_FRACTION = 1.0e-6
#: A grasp is released when the jaws open this much (m) beyond their distance at capture.
GRASP_RELEASE_OPENING = 1.0e-3

#: MuJoCo geom types an instrument's contact geometry may use (mjtGeom values).
SUPPORTED_GEOMS = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}

_NAN = np.nan
_EMPTY_INT = np.zeros(0, np.int64)


# --------------------------------------------------------------------------------------------
# geometry: where a line along a point's normal enters and leaves a primitive geom
# --------------------------------------------------------------------------------------------


def _quadratic_interval(a, b, c):
    """Roots ``lo <= hi`` of ``a s^2 + 2 b s + c = 0`` (NaN where none; ``a > 0`` assumed or 0)."""
    disc = b * b - a * c
    ok = (disc >= 0) & (a > 1e-300)
    root = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(ok, (-b - root) / a, _NAN)
        hi = np.where(ok, (-b + root) / a, _NAN)
    return lo, hi


def _slab(w, n, half):
    """Interval of ``s`` where ``|w + s n| <= half`` componentwise (NaN where empty).

    w, n : (m, k); half : (k,)
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - w) / n
        t2 = (half - w) / n
    inside = np.abs(w) <= half
    parallel = np.abs(n) < 1e-300
    lo_k = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi_k = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    lo, hi = lo_k.max(axis=1), hi_k.min(axis=1)
    empty = lo > hi
    return np.where(empty, _NAN, lo), np.where(empty, _NAN, hi)


def _intersect(a, b):
    """Intersection of two intervals; NaN (empty) propagates."""
    lo = np.maximum(a[0], b[0])
    hi = np.minimum(a[1], b[1])
    bad = ~(lo <= hi)
    return np.where(bad, _NAN, lo), np.where(bad, _NAN, hi)


def _union(a, b):
    """Hull of two intervals that overlap (parts of one convex shape); NaN-aware."""
    return np.fmin(a[0], b[0]), np.fmax(a[1], b[1])


def line_interval(kind: int, size, pos, mat, points, directions):
    """Where the lines ``points + s directions`` are inside a MuJoCo primitive geom.

    Parameters
    ----------
    kind : int
        MuJoCo geom type (``mjtGeom``): sphere 2, capsule 3, ellipsoid 4, cylinder 5, box 6.
    size : (3,) float
        The geom's ``size`` as MuJoCo stores it (radius / half-lengths, m).
    pos : (3,) float
        Geom centre (m), world.
    mat : (9,) or (3, 3) float
        Geom orientation (rows of the world-from-geom rotation, as ``data.geom_xmat``).
    points : (m, 3) float
        Line origins (m), world.
    directions : (m, 3) float
        Unit directions, world.

    Returns
    -------
    lo, hi : (m,) float
        The line is inside the geom for ``lo <= s <= hi`` (m along the direction); NaN where it
        misses. The geoms are convex, so that is one interval.
    """
    R = np.asarray(mat, dtype=float).reshape(3, 3)
    w = (np.asarray(points, dtype=float) - np.asarray(pos, dtype=float)) @ R  # local coordinates
    n = np.asarray(directions, dtype=float) @ R
    size = np.asarray(size, dtype=float)
    if kind == 2:  # sphere
        r = size[0]
        return _quadratic_interval(np.einsum("ij,ij->i", n, n), np.einsum("ij,ij->i", n, w),
                                   np.einsum("ij,ij->i", w, w) - r * r)
    if kind == 4:  # ellipsoid: scale to the unit sphere (s is unchanged)
        ws, ns = w / size, n / size
        return _quadratic_interval(np.einsum("ij,ij->i", ns, ns), np.einsum("ij,ij->i", ns, ws),
                                   np.einsum("ij,ij->i", ws, ws) - 1.0)
    if kind == 6:  # box
        return _slab(w, n, size[:3])
    if kind in (3, 5):  # capsule / cylinder: axis z, radius size[0], half-length size[1]
        r, half = size[0], size[1]
        side = _quadratic_interval(n[:, 0] ** 2 + n[:, 1] ** 2, n[:, 0] * w[:, 0] + n[:, 1] * w[:, 1],
                                   w[:, 0] ** 2 + w[:, 1] ** 2 - r * r)
        # A line parallel to the axis: inside the infinite cylinder for all s if within r.
        axial = (n[:, 0] ** 2 + n[:, 1] ** 2) <= 1e-300
        within = (w[:, 0] ** 2 + w[:, 1] ** 2) <= r * r
        side = (np.where(axial & within, -np.inf, side[0]), np.where(axial & within, np.inf, side[1]))
        body = _intersect(side, _slab(w[:, 2:3], n[:, 2:3], np.array([half])))
        if kind == 5:
            return body
        caps = []
        for z in (half, -half):
            c = w.copy()
            c[:, 2] -= z
            caps.append(_quadratic_interval(np.einsum("ij,ij->i", n, n), np.einsum("ij,ij->i", n, c),
                                            np.einsum("ij,ij->i", c, c) - r * r))
        return _union(_union(body, caps[0]), caps[1])
    raise ValueError(f"geom type {kind} is not supported for organ contact; use one of "
                     f"{sorted(SUPPORTED_GEOMS.values())}")


def outward_normal(kind: int, size, pos, mat, points):
    """Outward unit normal of a primitive geom at the surface point closest to each point.

    Parameters
    ----------
    kind, size, pos, mat
        As :func:`line_interval`.
    points : (m, 3) float
        Query points (m), world.

    Returns
    -------
    normals : (m, 3) float
        World frame; NaN rows for points inside the geom (no unique closest exterior point).
    """
    R = np.asarray(mat, dtype=float).reshape(3, 3)
    w = (np.asarray(points, dtype=float) - np.asarray(pos, dtype=float)) @ R
    size = np.asarray(size, dtype=float)
    if kind == 2:
        g = w
        inside = np.einsum("ij,ij->i", w, w) < size[0] ** 2
    elif kind == 3:
        axis = np.zeros_like(w)
        axis[:, 2] = np.clip(w[:, 2], -size[1], size[1])
        g = w - axis
        inside = np.einsum("ij,ij->i", g, g) < size[0] ** 2
    elif kind == 4:  # gradient of the scaled implicit function (exact on the surface)
        g = w / size ** 2
        inside = np.einsum("ij,ij->i", w / size, w / size) < 1.0
    elif kind in (5, 6):
        half = size[:3].copy() if kind == 6 else np.array([size[0], size[0], size[1]])
        if kind == 6:
            closest = np.clip(w, -half, half)
            g = w - closest
            inside = np.all(np.abs(w) < half, axis=1)
        else:
            rho = np.hypot(w[:, 0], w[:, 1])
            scale = np.where(rho > size[0], size[0] / np.maximum(rho, 1e-300), 1.0)
            closest = np.c_[w[:, 0] * scale, w[:, 1] * scale, np.clip(w[:, 2], -size[1], size[1])]
            g = w - closest
            inside = (rho < size[0]) & (np.abs(w[:, 2]) < size[1])
    else:
        raise ValueError(f"geom type {kind} is not supported for organ contact")
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (g / norm) @ R.T
    out[inside | (norm[:, 0] < 1e-300)] = np.nan
    return out


# Compiled versions of line_interval and outward_normal (one call per geom and step instead of a
# dozen NumPy calls); the NumPy versions above are their reference (tests/test_coupling.py).

def _compiled_geometry():
    global _GEOMETRY
    if _GEOMETRY is not None:
        return _GEOMETRY
    from numba import njit

    @njit(cache=True)
    def quad(a, b, c):
        disc = b * b - a * c
        if disc < 0.0 or a <= 1e-300:
            return np.nan, np.nan
        r = np.sqrt(disc)
        return (-b - r) / a, (-b + r) / a

    @njit(cache=True)
    def slab(w, n, half, lo, hi):
        for k in range(3):
            if abs(n[k]) < 1e-300:
                if abs(w[k]) > half[k]:
                    return np.nan, np.nan
                continue
            t1 = (-half[k] - w[k]) / n[k]
            t2 = (half[k] - w[k]) / n[k]
            if t1 > t2:
                t1, t2 = t2, t1
            lo = max(lo, t1)
            hi = min(hi, t2)
        if lo > hi:
            return np.nan, np.nan
        return lo, hi

    @njit(cache=True)
    def interval1(kind, size, pos, R, px, py, pz, dx, dy, dz):
        """Where the line (p + s d) is inside the geom: (lo, hi), NaN when it misses."""
        ax, ay, az = px - pos[0], py - pos[1], pz - pos[2]
        w0 = ax * R[0, 0] + ay * R[1, 0] + az * R[2, 0]
        w1 = ax * R[0, 1] + ay * R[1, 1] + az * R[2, 1]
        w2 = ax * R[0, 2] + ay * R[1, 2] + az * R[2, 2]
        n0 = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
        n1 = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
        n2 = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
        lo, hi = np.nan, np.nan
        if kind == 2:
            lo, hi = quad(n0 * n0 + n1 * n1 + n2 * n2, n0 * w0 + n1 * w1 + n2 * w2,
                          w0 * w0 + w1 * w1 + w2 * w2 - size[0] ** 2)
        elif kind == 4:
            a_ = (n0 / size[0]) ** 2 + (n1 / size[1]) ** 2 + (n2 / size[2]) ** 2
            b_ = n0 * w0 / size[0] ** 2 + n1 * w1 / size[1] ** 2 + n2 * w2 / size[2] ** 2
            c_ = (w0 / size[0]) ** 2 + (w1 / size[1]) ** 2 + (w2 / size[2]) ** 2 - 1.0
            lo, hi = quad(a_, b_, c_)
        elif kind == 6:
            lo, hi = -np.inf, np.inf
            for k in range(3):
                wk = w0 if k == 0 else (w1 if k == 1 else w2)
                nk = n0 if k == 0 else (n1 if k == 1 else n2)
                if abs(nk) < 1e-300:
                    if abs(wk) > size[k]:
                        return np.nan, np.nan
                    continue
                t1 = (-size[k] - wk) / nk
                t2 = (size[k] - wk) / nk
                if t1 > t2:
                    t1, t2 = t2, t1
                lo = max(lo, t1)
                hi = min(hi, t2)
            if lo > hi:
                return np.nan, np.nan
        else:  # capsule 3, cylinder 5: axis z, radius size[0], half-length size[1]
            r, h = size[0], size[1]
            ax2 = n0 * n0 + n1 * n1
            if ax2 <= 1e-300:
                if w0 * w0 + w1 * w1 <= r * r:
                    slo, shi = -np.inf, np.inf
                else:
                    slo, shi = np.nan, np.nan
            else:
                slo, shi = quad(ax2, n0 * w0 + n1 * w1, w0 * w0 + w1 * w1 - r * r)
            if slo == slo:
                if abs(n2) < 1e-300:
                    if abs(w2) <= h:
                        lo, hi = slo, shi
                else:
                    t1 = (-h - w2) / n2
                    t2 = (h - w2) / n2
                    if t1 > t2:
                        t1, t2 = t2, t1
                    lo, hi = max(slo, t1), min(shi, t2)
                    if lo > hi:
                        lo, hi = np.nan, np.nan
            if kind == 3:
                for z in (h, -h):
                    cl, ch = quad(n0 * n0 + n1 * n1 + n2 * n2, n0 * w0 + n1 * w1 + n2 * (w2 - z),
                                  w0 * w0 + w1 * w1 + (w2 - z) ** 2 - r * r)
                    if cl == cl:
                        if lo == lo:
                            lo, hi = min(lo, cl), max(hi, ch)
                        else:
                            lo, hi = cl, ch
        return lo, hi

    @njit(cache=True)
    def normal1(kind, size, pos, R, px, py, pz):
        """Outward unit normal (world) at the geom point closest to p; NaN inside."""
        ax, ay, az = px - pos[0], py - pos[1], pz - pos[2]
        w0 = ax * R[0, 0] + ay * R[1, 0] + az * R[2, 0]
        w1 = ax * R[0, 1] + ay * R[1, 1] + az * R[2, 1]
        w2 = ax * R[0, 2] + ay * R[1, 2] + az * R[2, 2]
        inside = False
        if kind == 2:
            g0, g1, g2 = w0, w1, w2
            inside = w0 * w0 + w1 * w1 + w2 * w2 < size[0] ** 2
        elif kind == 3:
            zc = min(max(w2, -size[1]), size[1])
            g0, g1, g2 = w0, w1, w2 - zc
            inside = g0 * g0 + g1 * g1 + g2 * g2 < size[0] ** 2
        elif kind == 4:
            g0, g1, g2 = w0 / size[0] ** 2, w1 / size[1] ** 2, w2 / size[2] ** 2
            inside = (w0 / size[0]) ** 2 + (w1 / size[1]) ** 2 + (w2 / size[2]) ** 2 < 1.0
        elif kind == 6:
            g0 = w0 - min(max(w0, -size[0]), size[0])
            g1 = w1 - min(max(w1, -size[1]), size[1])
            g2 = w2 - min(max(w2, -size[2]), size[2])
            inside = abs(w0) < size[0] and abs(w1) < size[1] and abs(w2) < size[2]
        else:
            rho = np.sqrt(w0 * w0 + w1 * w1)
            sc = size[0] / rho if rho > size[0] else 1.0
            g0, g1 = w0 - w0 * sc, w1 - w1 * sc
            g2 = w2 - min(max(w2, -size[1]), size[1])
            inside = rho < size[0] and abs(w2) < size[1]
        norm = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        if inside or norm < 1e-300:
            return np.nan, np.nan, np.nan
        return ((R[0, 0] * g0 + R[0, 1] * g1 + R[0, 2] * g2) / norm,
                (R[1, 0] * g0 + R[1, 1] * g1 + R[1, 2] * g2) / norm,
                (R[2, 0] * g0 + R[2, 1] * g1 + R[2, 2] * g2) / norm)

    @njit(cache=True)
    def interval(kind, size, pos, R, points, dirs, lo_out, hi_out):
        for i in range(points.shape[0]):
            lo_out[i], hi_out[i] = interval1(kind, size, pos, R, points[i, 0], points[i, 1],
                                             points[i, 2], dirs[i, 0], dirs[i, 1], dirs[i, 2])

    @njit(cache=True)
    def normal(kind, size, pos, R, points, out):
        for i in range(points.shape[0]):
            out[i, 0], out[i, 1], out[i, 2] = normal1(kind, size, pos, R, points[i, 0],
                                                      points[i, 1], points[i, 2])

    @njit(cache=True)
    def candidates(kind, size, half, pos, R, has_prev, ppos, pR, slack, first_contact,
                   coarse, vp_indptr, vp_indices, tcorners, tweights, rest, normals,
                   dirs, dir_geom, frozen, mark, stamp):
        """One geom's candidate points: broadphase on the coarse targets (the geom's oriented
        box grown by ``slack``), the points on those vertices' faces plus ``frozen``, their
        targets, directions towards the geom (kept ones, else minus the geom's outward normal
        at its last pose, else now, else the rest normal; a new point whose direction is
        against its rest normal is dropped unless this is the geom's first contact), and the
        interval of their lines ``rest + s m`` in the geom."""
        n = coarse.shape[0]
        verts = np.empty(n, np.int64)
        nv = 0
        best = np.inf
        w = np.empty(3)
        for v in range(n):
            inbox = True
            d2 = 0.0
            for a in range(3):
                x = 0.0
                for b in range(3):
                    x += (coarse[v, b] - pos[b]) * R[b, a]
                ex = abs(x) - half[a]
                if ex > slack:
                    inbox = False
                    break
                if ex > 0.0:
                    d2 += ex * ex
            if inbox:
                verts[nv] = v
                nv += 1
                if d2 < best:
                    best = d2
        if frozen.shape[0] == 0 and (nv == 0 or np.sqrt(best) > slack):
            return (np.empty(0, np.int64), np.empty(0), np.empty(0), np.empty(0),
                    np.empty((0, 3)), True)
        cap = 0
        for i in range(nv):
            cap += vp_indptr[verts[i] + 1] - vp_indptr[verts[i]]
        cap += frozen.shape[0]
        pts = np.empty(cap, np.int64)
        npt = 0
        for i in range(nv):
            v = verts[i]
            for q in range(vp_indptr[v], vp_indptr[v + 1]):
                j = vp_indices[q]
                if mark[j] != stamp:
                    mark[j] = stamp
                    pts[npt] = j
                    npt += 1
        for i in range(frozen.shape[0]):
            j = frozen[i]
            if mark[j] != stamp:
                mark[j] = stamp
                pts[npt] = j
                npt += 1
        out_p = np.empty(npt, np.int64)
        out_lo = np.empty(npt)
        out_hi = np.empty(npt)
        out_un = np.empty(npt)
        out_m = np.empty((npt, 3))
        c = 0
        for i in range(npt):
            j = pts[i]
            t0 = t1 = t2 = 0.0
            for q in range(3):
                wq = tweights[j, q]
                if wq != 0.0:
                    v = tcorners[j, q]
                    t0 += wq * coarse[v, 0]
                    t1 += wq * coarse[v, 1]
                    t2 += wq * coarse[v, 2]
            if dir_geom[j] >= 0:
                m0, m1, m2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
            else:
                d0 = np.nan
                if has_prev:
                    d0, d1, d2 = normal1(kind, size, ppos, pR, t0, t1, t2)
                if d0 != d0:
                    d0, d1, d2 = normal1(kind, size, pos, R, t0, t1, t2)
                if d0 == d0:
                    m0, m1, m2 = -d0, -d1, -d2
                else:
                    m0, m1, m2 = normals[j, 0], normals[j, 1], normals[j, 2]
                if not first_contact:
                    if m0 * normals[j, 0] + m1 * normals[j, 1] + m2 * normals[j, 2] <= 0.0:
                        continue
            lo, hi = interval1(kind, size, pos, R, rest[j, 0], rest[j, 1], rest[j, 2], m0, m1, m2)
            if lo != lo:
                continue
            out_p[c] = j
            out_lo[c] = lo
            out_hi[c] = hi
            out_un[c] = (t0 - rest[j, 0]) * m0 + (t1 - rest[j, 1]) * m1 + (t2 - rest[j, 2]) * m2
            out_m[c, 0], out_m[c, 1], out_m[c, 2] = m0, m1, m2
            c += 1
        return out_p[:c], out_lo[:c], out_hi[:c], out_un[:c], out_m[:c], False

    _GEOMETRY = (interval, normal, candidates)
    return _GEOMETRY


_GEOMETRY = None


def _line_interval_fast(kind, size, pos, mat, points, directions):
    """:func:`line_interval`, compiled."""
    interval = _compiled_geometry()[0]
    m = len(points)
    lo, hi = np.empty(m), np.empty(m)
    interval(int(kind), np.asarray(size, dtype=float), np.asarray(pos, dtype=float),
             np.asarray(mat, dtype=float).reshape(3, 3), np.ascontiguousarray(points, dtype=float),
             np.ascontiguousarray(directions, dtype=float), lo, hi)
    return lo, hi


def _outward_normal_fast(kind, size, pos, mat, points):
    """:func:`outward_normal`, compiled."""
    normal = _compiled_geometry()[1]
    out = np.empty((len(points), 3))
    normal(int(kind), np.asarray(size, dtype=float), np.asarray(pos, dtype=float),
           np.asarray(mat, dtype=float).reshape(3, 3), np.ascontiguousarray(points, dtype=float), out)
    return out


# --------------------------------------------------------------------------------------------
# contact points and the masked compliance between them
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class ContactPoints:
    """The organ's contact points: its particles, with their coarse faces and rest normals.

    Attributes
    ----------
    rest : (p, 3) float
        Rest positions (m), organ's world frame.
    normals : (p, 3) float
        Unit outward rest normals (barycentric blend of area-weighted vertex normals).
    corners : (p, 3) int
        Coarse vertices of each point's face.
    weights : (p, 3) float
        Barycentric weights on those vertices.
    """

    rest: np.ndarray
    normals: np.ndarray
    corners: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_mesh(cls, vertices, faces, face, barycentric):
        """Points on a coarse mesh given by face and barycentric coordinates.

        Parameters
        ----------
        vertices : (n, 3) float
        faces : (f, 3) int
        face : (p,) int
        barycentric : (p, 3) float
        """
        vertices = np.asarray(vertices, dtype=float)
        faces = np.asarray(faces, dtype=np.int64)
        face = np.asarray(face, dtype=np.int64)
        w = np.asarray(barycentric, dtype=float)
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * normal
        vn = np.zeros_like(vertices)
        for k in range(3):
            np.add.at(vn, faces[:, k], cross)
        vn /= np.linalg.norm(vn, axis=1, keepdims=True)
        corners = faces[face]
        normals = np.einsum("pk,pkj->pj", w, vn[corners])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        rest = np.einsum("pk,pkj->pj", w, vertices[corners])
        return cls(rest=rest, normals=normals, corners=corners, weights=w)

    @classmethod
    def refined(cls, vertices, faces):
        """The coarse vertices, the midpoints of the coarse edges and the face centroids.

        About 6 points per coarse vertex, 2x denser than the vertices: instruments narrower
        than the coarse mesh spacing (a 4 mm jaw on a 7 mm liver mesh) still find points to
        press. The first ``n`` points are the vertices, in order.
        """
        faces = np.asarray(faces, dtype=np.int64)
        n, f = len(vertices), len(faces)
        vface = np.empty(n, dtype=np.int64)
        vface[faces.ravel()] = np.repeat(np.arange(f), 3)
        vbary = (faces[vface] == np.arange(n)[:, None]).astype(float)
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        edges, first = np.unique(edges, axis=0, return_index=True)
        eface = first % f
        ebary = 0.5 * ((faces[eface] == edges[:, :1]) | (faces[eface] == edges[:, 1:])).astype(float)
        face = np.r_[vface, eface, np.arange(f)]
        bary = np.r_[vbary, ebary, np.full((f, 3), 1.0 / 3.0)]
        return cls.from_mesh(vertices, faces, face, bary)

    def __len__(self) -> int:
        return len(self.rest)


class MaskedCompliance:
    """Small dense blocks of the organ's compliance between contact points.

    ``C[p, q]`` (3 x 3, m/N) is the displacement of point ``p`` per unit force applied at point
    ``q``, exactly as :class:`mjbem.organ.Organ` computes targets: the force is split over the
    point's face corners, the part on held corners goes into the support, the rest is spread by
    the pressure mask and multiplied by the BEM compliance. With the mask folded into the
    operator (:meth:`mjbem.bem.Compliance.masked`) a block reads only the rows and columns of
    the touched points' face corners.

    Parameters
    ----------
    response : mjbem.bem.Compliance
        The masked compliance (``compliance.masked(mask.matrix)``, or the plain compliance
        when there is no mask).
    points : ContactPoints
    """

    def __init__(self, response, points: ContactPoints):
        self.response = response
        self.points = points
        fixed = np.asarray(response.fixed, dtype=bool)
        self._position = np.full(len(fixed), -1, dtype=np.int64)
        self._position[response.free] = np.arange(len(response.free))
        self._unit = _unit_operator(response)
        self._E = float(response.young_modulus)
        pos = self._position[points.corners]                       # (p, 3), -1 on held corners
        self._weights = np.where(pos >= 0, points.weights, 0.0)
        self._dof = 3 * np.maximum(pos, 0)[:, :, None] + np.arange(3)   # (p, 3 corners, 3)
        #: (p,) bool: points entirely on held vertices (no compliance: they cannot move)
        self.held = ~(self._weights > 0).any(axis=1)

    @classmethod
    def of_organ(cls, organ, points: ContactPoints) -> "MaskedCompliance":
        """The operator an :class:`mjbem.organ.Organ` steps with (shared, not copied)."""
        response = getattr(organ, "_response", None)
        if response is None:
            response = organ.compliance
            if organ.mask is not None:
                response = response.masked(organ.mask.matrix)
        return cls(response, points)

    @property
    def young_modulus(self) -> float:
        return self._E

    def constraint_matrix(self, points, directions):
        """``A_ij = e_i^T C[p_i, p_j] e_j`` for constraints on ``points`` along ``directions``.

        Computed at the vertex level: ``A = Y X Y^T`` with ``X`` the compliance between the
        touched points' face corners (one gather of ``(3 v)^2`` entries) and ``Y`` the sparse
        map of each constraint onto its corners (barycentric weight times direction), so the
        cost grows with the touched area, not with the number of points squared times 81.

        Parameters
        ----------
        points : (c,) int
        directions : (c, 3) float

        Returns
        -------
        A : (c, c) float (m/N)
        """
        points = np.asarray(points, dtype=np.int64)
        c = len(points)
        if c == 0:
            return np.zeros((0, 0))
        corners = self.points.corners[points]                      # (c, 3)
        verts, slot = np.unique(corners.ravel(), return_inverse=True)
        pos = self._position[verts]
        free = pos >= 0
        X = np.zeros((3 * len(verts), 3 * len(verts)))
        if free.any():
            dof = (3 * pos[free][:, None] + np.arange(3)).ravel()
            sub = np.asarray(self._unit[np.ix_(dof, dof)], dtype=float).T / self._E
            fdof = (3 * np.flatnonzero(free)[:, None] + np.arange(3)).ravel()
            X[np.ix_(fdof, fdof)] = sub
        w = self._weights[points]                                  # (c, 3) free weights
        vals = (w[:, :, None] * np.asarray(directions, dtype=float)[:, None, :]).reshape(c, 9)
        cols = (3 * slot.reshape(c, 3)[:, :, None] + np.arange(3)).reshape(c, 9)
        Y = np.zeros((c, 3 * len(verts)))
        np.add.at(Y, (np.repeat(np.arange(c), 9), cols.ravel()), vals.ravel())
        return Y @ X @ Y.T

    def block(self, rows, cols) -> np.ndarray:
        """``C[rows, cols]`` as a ``(3 len(rows), 3 len(cols))`` float64 array (m/N)."""
        rows = np.asarray(rows, dtype=np.int64)
        cols = np.asarray(cols, dtype=np.int64)
        P, Q = rows.size, cols.size
        if P == 0 or Q == 0:
            return np.zeros((3 * P, 3 * Q))
        # unit[force dof, displacement dof]: force at Q's corners, displacement at P's corners
        G = self._unit[np.ix_(self._dof[cols].ravel(), self._dof[rows].ravel())]
        G = G.reshape(Q, 3, 3, P, 3, 3).astype(float)                  # q, c', b, p, c, a
        C = np.einsum("qdbpca,pc,qd->paqb", G, self._weights[rows], self._weights[cols])
        return C.reshape(3 * P, 3 * Q) / self._E


def _unit_operator(compliance):
    """The compliance's transposed unit operator ``(3 n_free, 3 n_free)`` float32, E = 1 Pa.

    Uses :class:`mjbem.bem.Compliance`'s stored array when present (no copy); otherwise builds
    it once from ``compliance.matrix()``.
    """
    unit = getattr(compliance, "_unit", None)
    if unit is not None:
        return unit
    free = np.asarray(compliance.free)
    dof = (3 * free[:, None] + np.arange(3)).ravel()
    return np.ascontiguousarray(
        (np.asarray(compliance.matrix())[np.ix_(dof, dof)] * compliance.young_modulus).T,
        dtype=np.float32)


# --------------------------------------------------------------------------------------------
# the complementarity solve
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ContactSolution:
    """Result of :func:`solve_contacts`.

    Attributes
    ----------
    points : (k,) int
        Contact points that carry force (active normal contacts, then grasped points).
    forces : (k, 3) float
        Forces on the organ at those points (N), world frame.
    owner : (k,) int
        Index (into the ``owners`` given) of the instrument geom or grasp each force belongs to.
    stiffness_rows : dict
        ``dF/dx`` data for the implicit instrument forces (see :func:`solve_contacts`).
    iterations : int
        Active-set changes.
    """

    points: np.ndarray
    forces: np.ndarray
    owner: np.ndarray
    stiffness: np.ndarray
    iterations: int


def _skew(r):
    """``[r]x`` for each row of ``r (m, 3)``: ``(m, 3, 3)`` with ``[r]x v = r x v``."""
    z = np.zeros(len(r))
    return np.stack([np.stack([z, -r[:, 2], r[:, 1]], -1),
                     np.stack([r[:, 2], z, -r[:, 0]], -1),
                     np.stack([-r[:, 1], r[:, 0], z], -1)], axis=1)


def solve_contacts(A, rhs, unilateral, G=None, warm=None):
    """Unilateral contacts and bilateral (stick) constraints, by the capacitance method.

    Constraint ``i`` acts on a point along a unit direction ``e_i``: the organ receives the
    force ``z_i e_i`` there, and the point's displacement ``u`` must satisfy ``e_i . u >= rhs_i``
    with ``z_i >= 0`` and complementarity (unilateral: a frictionless contact, ``e = -m``
    pushing the point away from the instrument), or ``e_i . u = rhs_i`` with any ``z_i``
    (bilateral: a grasped point held tangentially by its jaw). The displacements are linear in
    the forces, ``e . u = A z`` with ``A_ij = e_i^T C[p_i, p_j] e_j`` (the capacitance matrix
    of the touched points, :meth:`MaskedCompliance.constraint_matrix`). An active set solves
    it: solve with the current set, drop adhesive contacts, add penetrating ones, repeat
    (whole blocks first, then one at a time).

    Parameters
    ----------
    A : (c, c) float
        Constraint-space compliance (m/N).
    rhs : (c,) float
        Required displacement along ``e_i`` (m).
    unilateral : (c,) bool
    G : (c, 6 b) float, optional
        Rate of each ``rhs_i`` per rigid motion (translation, rotation) of the ``b``
        instrument bodies: ``[e_i, r_i x e_i]`` in the columns of the body owning ``i``.
    warm : (c,) bool, optional
        Initial active set of the unilateral constraints (e.g. the last step's).

    Returns
    -------
    z : (c,) float
        Constraint forces (N) along ``e``; zero on inactive contacts.
    stiffness : (6 b, 6 b) float
        ``K = -dW/dq = G^T A^-1 G`` over the active set: how the wrench (force, torque about
        the reference point) the organ exerts on the bodies changes when they translate /
        rotate (N/m, N, N m); symmetric positive semi-definite for a symmetric ``A``.
    iterations : int
        Active-set changes.
    active : (c,) bool
        Constraints carrying force (all bilateral ones, the active contacts).
    """
    rhs = np.asarray(rhs, dtype=float)
    uni = np.asarray(unilateral, dtype=bool)
    nc = len(rhs)
    A = np.array(A, dtype=float)
    if nc:
        A += np.eye(nc) * (REGULARIZATION * np.mean(np.abs(np.diag(A))))
    tol = COMPLEMENTARITY_RTOL * max(1e-12, float(np.max(np.abs(rhs))) if nc else 0.0)

    active = (rhs > 0) | ~uni if warm is None else (np.asarray(warm, dtype=bool) | ~uni)
    if warm is not None and not active[uni].any():
        active = (rhs > 0) | ~uni
    z = np.zeros(nc)
    iterations = 0
    while True:
        z[:] = 0.0
        if active.any():
            z[active] = _solve(A[np.ix_(active, active)], rhs[active])
        neg = active & uni & (z < 0)
        slack = A @ z - rhs
        viol = ~active & (slack < -tol)
        if not neg.any() and not viol.any():
            break
        iterations += 1
        if iterations > MAX_ACTIVE_SET_ITERATIONS:
            # dependent constraints (points close together on one face) can make the pivots
            # cycle: finish with projected Gauss-Seidel from the current forces, which
            # converges for a positive semi-definite A whatever its rank
            z = _pgs(A, rhs, uni, np.where(uni, np.maximum(z, 0.0), z), PGS_SWEEPS, tol)
            active = ~uni | (z > 0)
            break
        if iterations <= BLOCK_ITERATIONS:   # block pivots first: drop all adhesive, add all
            active[neg] = False                  # penetrating (a few solves for a big patch)
            if not neg.any():
                active[viol] = True
        elif neg.any():  # then one change at a time (cannot cycle): most adhesive out first
            active[np.flatnonzero(neg)[np.argmin(z[neg])]] = False
        else:            # ... else the most penetrating in
            active[np.flatnonzero(viol)[np.argmin(slack[viol])]] = True
    z = np.where(active, z, 0.0)
    z[uni] = np.maximum(z[uni], 0.0)

    nb = 0 if G is None else G.shape[1]
    K = np.zeros((nb, nb))
    if nb and active.any():
        # from the symmetric part of A (the BEM operator is symmetric to a few per cent) and
        # its positive spectrum: K is positive semi-definite, so the implicit force damps
        Aa = A[np.ix_(active, active)]
        w, V = np.linalg.eigh(0.5 * (Aa + Aa.T))
        keep = w > RANK_RTOL * max(float(w.max()), 1e-300)
        GV = Ga_V = G[active].T @ V[:, keep]
        K = (GV / w[keep]) @ Ga_V.T
    return z, K, iterations, active


def _pgs(A, rhs, uni, z0, sweeps, tol):
    """Projected Gauss-Seidel on ``A z >= rhs`` (unilateral rows, ``z >= 0``, complementary)
    and ``A z = rhs`` (bilateral rows), from ``z0``."""
    from numba import njit

    global _pgs_kernel
    if _pgs_kernel is None:
        @njit(cache=True)
        def kernel(A, rhs, uni, z, sweeps, tol):
            n = len(rhs)
            for _ in range(sweeps):
                change = 0.0
                for i in range(n):
                    r = rhs[i]
                    for j in range(n):
                        r -= A[i, j] * z[j]
                    new = z[i] + r / A[i, i]
                    if uni[i] and new < 0.0:
                        new = 0.0
                    d = abs(new - z[i]) * A[i, i]
                    if d > change:
                        change = d
                    z[i] = new
                if change < tol:
                    break
            return z

        _pgs_kernel = kernel
    return _pgs_kernel(np.ascontiguousarray(A), rhs.astype(float), uni.astype(np.bool_),
                       z0.astype(float).copy(), int(sweeps), float(tol))


_pgs_kernel = None


def _solve(A, b):
    """``A^-1 b``, or ``A^+ b`` (minimum-norm least squares, singular values below
    :data:`RANK_RTOL` of the largest dropped) when ``A`` is (nearly) singular. Contact points
    close together on one coarse face constrain the same few vertex displacements: their rows
    of ``A`` are (nearly) dependent, and a plain solve would give huge, opposite forces on them;
    the pseudo-inverse spreads the force over them and keeps it finite."""
    try:
        x = np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        x = None
    if x is not None and np.all(np.isfinite(x)):
        # a well-posed answer moves the points by about rhs: forces ~ rhs / diag(A)
        scale = np.max(np.abs(b)) / max(float(np.min(np.abs(np.diag(A)))), 1e-300)
        if np.max(np.abs(x)) <= 1e3 * scale:
            return x
    return np.linalg.lstsq(A, b, rcond=RANK_RTOL)[0]


def implicit_forces(force, stiffness, inverse_inertia, velocity, dt, other_acceleration=None):
    """Backward-Euler contact forces for instruments with degrees of freedom.

    ``F_applied = (I + dt^2 K A)^-1 (F - dt K (v + dt a_other))``: the force the contact spring
    ``F(x) ~ F - K (x - x_now)`` has at the end of the step when the application points move
    with ``v_next = v + dt (A F_applied + a_other)``, so a stiff organ cannot make the instrument
    ring or explode, whatever ``dt``. ``a_other`` is the acceleration the other forces give the
    points (the caller estimates it from the last step); at rest ``a_other = -A F`` and
    ``F_applied = F`` exactly.

    Parameters
    ----------
    force : (3 b,) float
        Contact force on each application point now (N).
    stiffness : (3 b, 3 b) float
        ``K = -dF/dx`` (N/m).
    inverse_inertia : (3 b, 3 b) float
        ``A = J M^-1 J^T`` at the application points (1/kg).
    velocity : (3 b,) float
        ``v = J qvel`` (m/s).
    dt : float
        Step (s).
    other_acceleration : (3 b,) float, optional
        ``a_other`` (m/s^2); default 0.

    Returns
    -------
    (3 b,) float
    """
    n = len(force)
    lhs = np.eye(n) + dt * dt * stiffness @ inverse_inertia
    v = np.asarray(velocity, dtype=float)
    if other_acceleration is not None:
        v = v + dt * np.asarray(other_acceleration, dtype=float)
    return np.linalg.solve(lhs, force - dt * stiffness @ v)


# --------------------------------------------------------------------------------------------
# instruments and the coupling
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Instrument:
    """One instrument as the coupling sees it.

    Attributes
    ----------
    name : str
    geoms : (g,) int
        Its contact geoms (MuJoCo ids, primitive types only).
    jaws : tuple of two int, optional
        For a grasper: its two jaw bodies. Points squeezed by both jaws at once are grasped.
    """

    name: str
    geoms: np.ndarray
    jaws: tuple | None = None
    root: int = -1


@dataclasses.dataclass
class _Grasp:
    instrument: int
    points: np.ndarray        # (g,) contact point ids (coarse vertices)
    body: int                 # the grasper's root body, which holds them
    local: np.ndarray         # (g, 3) positions in that body's frame (m)
    opening: float            # jaw distance at capture (m)
    stops: list = dataclasses.field(default_factory=list)  # (joint, original range) to restore


class OrganCoupling:
    """Instrument contacts with one organ inside a MuJoCo model.

    The organ lives in its own frame (its model's coordinates, where its compliance was
    computed); ``pos`` and ``rot`` place it in the world. Contacts are solved in the organ frame;
    forces and positions handed to MuJoCo are in the world frame.

    Parameters
    ----------
    organ : mjbem.organ.Organ
    model : mujoco.MjModel
    instruments : list of Instrument
    pos : (3,) float
        Organ frame origin in the world (m).
    rot : (3, 3) float
        World-from-organ rotation.
    grasp : bool
        Whether graspers grasp (points squeezed by both jaws follow them).

    Attributes
    ----------
    points : ContactPoints
        The organ's contact points (its particles), organ frame.
    solution : ContactSolution or None
        The last step's contact forces (organ frame).
    instrument_forces : (i, 3) float
        Force the organ exerts on each instrument (N), world frame, at the last step.
    inside : (i,) bool
        Instruments reported as having started inside the organ: they exert no force until
        they are out.
    held_contacts : int
        Points on the held region inside an instrument at the last step (reported; they
        cannot move and take no force).
    """

    def __init__(self, organ, model, instruments, *, pos=(0.0, 0.0, 0.0), rot=None,
                 grasp: bool = True):
        self.organ = organ
        self.instruments = list(instruments)
        self.grasp_enabled = bool(grasp)
        self.pos = np.asarray(pos, dtype=float).reshape(3)
        self.rot = np.eye(3) if rot is None else np.asarray(rot, dtype=float).reshape(3, 3)
        surfaces = organ.surfaces
        cv = np.asarray(surfaces.coarse.vertices, dtype=float)
        n = len(cv)
        rest = np.asarray(organ.rest_positions)
        # Contact points: the coarse vertices, edge midpoints and face centroids when the first
        # particles are the coarse vertices (mjbem.surfaces' convention), else the particles.
        self._refined = len(rest) >= n and np.allclose(rest[:n], cv, rtol=0, atol=1e-12)
        if self._refined:
            self.points = ContactPoints.refined(cv, surfaces.coarse.faces)
        else:
            self.points = ContactPoints.from_mesh(cv, surfaces.coarse.faces, surfaces.particles.face,
                                                  surfaces.particles.barycentric)
        self._n_coarse = n
        # vertex -> contact points incidence (broadphase), longest coarse edge
        if self._refined:
            w = self.points.weights > 0
            rows = self.points.corners[w]
            cols = np.broadcast_to(np.arange(len(self.points))[:, None], w.shape)[w]
            inc = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(self.points)))
            self._vp_indptr, self._vp_indices = inc.indptr, inc.indices.astype(np.int64)
        else:                               # the particles themselves: identity incidence
            self._vp_indptr = np.arange(len(self.points) + 1, dtype=np.int64)
            self._vp_indices = np.arange(len(self.points), dtype=np.int64)
        cf = np.asarray(surfaces.coarse.faces)
        self._edge_max = float(np.max(np.linalg.norm(cv[cf] - cv[np.roll(cf, 1, axis=1)], axis=2)))
        # how a point's target follows from the broadphase array (coarse targets, or particles)
        if self._refined:
            self._t_corners = np.ascontiguousarray(self.points.corners)
            self._t_weights = np.ascontiguousarray(self.points.weights)
        else:
            p_ = len(self.points)
            self._t_corners = np.repeat(np.arange(p_)[:, None], 3, axis=1)
            self._t_weights = np.tile([1.0, 0.0, 0.0], (p_, 1))
        self._mark = np.zeros(len(self.points), np.int64)
        self._stamp = 0
        self._kernel = _compiled_geometry()[2]
        self.C = MaskedCompliance.of_organ(organ, self.points)
        self._geoms = np.asarray([g for ins in self.instruments for g in ins.geoms], dtype=np.int64)
        self._geom_instrument = np.asarray(
            [k for k, ins in enumerate(self.instruments) for _ in ins.geoms], dtype=np.int64)
        for g in self._geoms:
            if int(model.geom_type[g]) not in SUPPORTED_GEOMS:
                raise ValueError(f"instrument geom {g} has type {int(model.geom_type[g])}; organ "
                                 f"contact supports {sorted(SUPPORTED_GEOMS.values())}")
        self._geom_type = [int(model.geom_type[g]) for g in self._geoms]
        self._geom_size = np.asarray(model.geom_size[self._geoms], dtype=float)
        self._geom_rbound = np.asarray(model.geom_rbound[self._geoms], dtype=float)
        self._half_extents = np.array([_half_extents(t, sz) for t, sz in
                                       zip(self._geom_type, self._geom_size)]).reshape(-1, 3)
        self._geom_body = np.asarray(model.geom_bodyid[self._geoms], dtype=np.int64)
        self._body_has_dofs = {int(b): _has_dofs(model, b) for b in np.unique(self._geom_body)}
        self._has_jaws = any(ins.jaws is not None for ins in self.instruments)
        self._rest_lo = self.points.rest.min(axis=0)
        self._rest_hi = self.points.rest.max(axis=0)
        self.reset()

    # -----------------------------------------------------------------------------------------
    # state
    # -----------------------------------------------------------------------------------------

    def reset(self, model=None) -> None:
        """Forget contacts, grasps, external loads and reports (the organ resets itself); with
        ``model``, restore the jaw ranges that grasps narrowed."""
        for grasp in getattr(self, "grasps", []):
            if model is not None:
                self._restore_stops(model, grasp)
        g = len(self._geoms)
        self._prev_geom_pose = None
        self._touching = np.zeros(g, bool)
        self._inside_geom = np.zeros(g, bool)
        self.inside = np.zeros(len(self.instruments), bool)
        self.grasps: list[_Grasp] = []
        self.instrument_forces = np.zeros((len(self.instruments), 3))
        self.solution = None
        self.held_contacts = 0
        self._warm = np.zeros(0, np.int64)
        self._last_active = np.zeros(0, np.int64)
        self._dir = np.zeros((len(self.points), 3))          # frozen push directions (m)
        self._dir_geom = np.full(len(self.points), -1, np.int64)
        self._external = None
        self._box, self._box_key = None, None
        self._applied_bodies = np.zeros(0, np.int64)
        self._applied = np.zeros((0, 6))
        self.stats = {"candidates": 0, "active": 0, "grasped": 0, "iterations": 0}

    def set_external_forces(self, particles=None, forces=None) -> None:
        """Loads on the organ other than the instruments': forces (N, world frame) at particles,
        e.g. MuJoCo contacts of other bodies with the collision surface. Held until replaced;
        ``None`` clears them."""
        if particles is None or len(particles) == 0:
            self._external = None
            return
        f = np.asarray(forces, dtype=float).reshape(-1, 3) @ self.rot   # world -> organ frame
        self._external = (np.asarray(particles, dtype=np.int64), f)

    def _near_geoms(self, gpos, gmat, moved) -> np.ndarray:
        """(g,) bool: geoms whose world-aligned box, grown by the slack, meets the box of the
        organ's targets (or that hold points from the last step)."""
        box_lo, box_hi = self._target_box(self._coarse_targets())
        ext = np.einsum("gij,gj->gi", np.abs(gmat), self._half_extents)   # (g, 3) world half-box
        slack = (CONTACT_MARGIN + moved + self._edge_max)[:, None]
        near = np.all((gpos + ext + slack >= box_lo) & (gpos - ext - slack <= box_hi), axis=1)
        if self._warm.size:
            near[np.unique(self._dir_geom[self._warm])] = True
        return near

    def _target_box(self, coarse):
        """Bounding box of the coarse targets; recomputed only when the targets moved."""
        key = (self.organ.settled, self.organ.time if not self.organ.settled else None)
        if self._box_key != key or self._box is None:
            self._box = (coarse.min(axis=0), coarse.max(axis=0))
            self._box_key = key if self.organ.settled else None
        return self._box

    def _coarse_targets(self) -> np.ndarray:
        """(n, 3) targets of the coarse vertices (refined points), or of the particles."""
        t = self.organ.particle_targets
        return t[: self._n_coarse] if self._refined else t

    def _points_of(self, verts) -> np.ndarray:
        """Contact points with a face corner among ``verts`` (sorted, unique)."""
        if not self._refined:
            return np.asarray(verts, dtype=np.int64)
        if len(verts) == 0:
            return np.zeros(0, np.int64)
        ptr, ind = self._vp_indptr, self._vp_indices
        return np.unique(np.concatenate([ind[ptr[v] : ptr[v + 1]] for v in verts]))

    def point_targets(self, idx=None) -> np.ndarray:
        """Current elastic target positions of contact points (organ frame, m)."""
        if not self._refined:
            t = self.organ.particle_targets
            return t if idx is None else t[idx]
        coarse = self.organ.particle_targets[: self._n_coarse]
        pts = self.points
        if idx is None:
            return np.einsum("pk,pkj->pj", pts.weights, coarse[pts.corners])
        return np.einsum("pk,pkj->pj", pts.weights[idx], coarse[pts.corners[idx]])

    def point_positions(self, idx=None) -> np.ndarray:
        """Current positions of contact points on the organ's particle surface (organ frame, m)."""
        x = self.organ.particle_positions
        if not self._refined:
            return x if idx is None else x[idx]
        pts = self.points
        idx = np.arange(len(pts)) if idx is None else idx
        return np.einsum("pk,pkj->pj", pts.weights[idx], x[: self._n_coarse][pts.corners[idx]])

    # frames -----------------------------------------------------------------------------------

    def to_organ(self, p):
        """World points (m, 3) -> organ frame."""
        return (np.asarray(p) - self.pos) @ self.rot

    def to_world(self, p):
        """Organ-frame points (m, 3) -> world."""
        return np.asarray(p) @ self.rot.T + self.pos

    # -----------------------------------------------------------------------------------------
    # one step
    # -----------------------------------------------------------------------------------------

    def step(self, model, data, dt: float) -> None:
        """One coupling step at the current MuJoCo pose (call between ``mj_step1`` and
        ``mj_step2``): contacts, organ load and ``organ.step(dt)``, contact particles on the
        instruments, ``data.xfrc_applied`` of instrument bodies with dofs, ``instrument_forces``.
        """
        organ, pts = self.organ, self.points
        if self.C.young_modulus != organ.material.young_modulus:   # material changed
            self.C = MaskedCompliance.of_organ(organ, pts)

        # 1. instrument geoms in the organ frame, and how far each moved since the last step
        gpos = self.to_organ(data.geom_xpos[self._geoms])
        gmat = np.einsum("ji,gjk->gik", self.rot, data.geom_xmat[self._geoms].reshape(-1, 3, 3))
        moved = (np.zeros(len(gpos)) if self._prev_geom_pose is None
                 else np.linalg.norm(gpos - self._prev_geom_pose[0], axis=1))

        # 2. candidates, the direction each is pushed in, and their required displacement
        near = self._near_geoms(gpos, gmat, moved)
        cand, req, cgeom, un, mdir = self._candidates(near, gpos, gmat, moved)
        # nothing touched, held or loaded: an untouched organ costs (almost) nothing
        if not cand.size and not self.grasps and not self._warm.size and self._external is None:
            self._prev_geom_pose = (gpos, gmat)
            if self.solution is None or self.solution.points.size:
                organ.clear_forces()
                self.solution = ContactSolution(_EMPTY_INT, np.zeros((0, 3)), _EMPTY_INT,
                                                np.zeros((0, 0)), 0)
                self.instrument_forces[:] = 0.0
                self.stats.update(candidates=0, active=0, grasped=0, iterations=0)
                self._apply_to_bodies(model, data, _EMPTY_INT, _EMPTY_INT, None, None, None, dt)
            organ.step(dt)
            return

        self._prev_geom_pose = (gpos, gmat)

        # 3. grasps: capture tissue both jaws press, release when the jaws open. The grasped
        #    vertices follow the grasper rigidly; its own contacts are left to the grasp.
        self._update_grasps(model, data, None, cand, req, cgeom, un)
        gp, gbody, glocal, ginstr = self._grasped()
        if gp.size:
            keep = ~np.isin(self._geom_instrument[cgeom], ginstr) & ~np.isin(cand, gp)
            cand, req, cgeom, mdir = cand[keep], req[keep], cgeom[keep], mdir[keep]
        gtarget = self.to_organ(data.xpos[gbody] + np.einsum(
            "gij,gj->gi", data.xmat[gbody].reshape(-1, 3, 3), glocal))

        # 4. capacitance solve on the touched points: each point's displacement from rest
        #    along e = -m must reach the geom's surface on its line (less what the external
        #    loads give); a grasped point's tangential displacement is the jaw's.
        ids = np.unique(np.r_[cand, gp]).astype(np.int64)
        cbody = self._geom_body[cgeom]
        owners = np.unique(np.r_[cbody, gbody]).astype(np.int64)
        K = np.zeros((6 * len(owners), 6 * len(owners)))
        com = self.to_organ(data.xipos[owners])              # owners' reference points
        iters = 0
        f_pts, f_org = np.zeros(0, np.int64), np.zeros((0, 3))
        f_owner = f_instr = np.zeros(0, np.int64)
        self._warm = np.zeros(0, np.int64)
        self._dir_geom[:] = -1
        if ids.size:
            u_ext = self._external_displacement(ids)
            slot = np.searchsorted(ids, cand)
            gslot = np.searchsorted(ids, gp)
            point = np.r_[slot, np.repeat(gslot, 3)]
            e = np.r_[-mdir, np.tile(np.eye(3), (len(gp), 1))]
            held = gtarget - pts.rest[gp] - u_ext[gslot]
            rhs = np.r_[req - np.einsum("ij,ij->i", -mdir, u_ext[slot]), held.ravel()]
            uni = np.r_[np.ones(len(cand), bool), np.zeros(3 * len(gp), bool)]
            body = np.r_[cbody, np.repeat(gbody, 3)]
            own = np.searchsorted(owners, body)
            arm = np.r_[self.point_targets(cand), np.repeat(gtarget, 3, axis=0)] - com[own]
            G = np.zeros((len(rhs), 6 * len(owners)))
            rows = np.arange(len(rhs))
            for k in range(3):
                G[rows, 6 * own + k] = e[:, k]
                G[rows, 6 * own + 3 + k] = np.cross(arm, e)[:, k]
            warm = np.r_[np.isin(cand, self._last_active), np.ones(3 * len(gp), bool)]
            A = self.C.constraint_matrix(ids[point], e)
            dynamic = any(self._body_has_dofs.get(int(b), False) for b in owners)
            z, K, iters, active = solve_contacts(A, rhs, uni, G if dynamic else None, warm=warm)
            if not dynamic:
                K = np.zeros((6 * len(owners), 6 * len(owners)))
            ac = active[: len(cand)]
            self._last_active = cand[ac]
            self._warm = cand[ac]
            # directions stay fixed while a point is in contact
            self._dir_geom[cand[ac]] = cgeom[ac]
            self._dir[cand[ac]] = mdir[ac]
            # forces on the organ per point (N): sum of its constraints' z e
            force = np.zeros((len(ids), 3))
            np.add.at(force, point, z[:, None] * e)
            carry = np.flatnonzero(np.any(force != 0.0, axis=1))
            f_pts, f_org = ids[carry], force[carry]
            # which instrument body each loaded point belongs to (its deepest geom, or its jaw)
            pbody = np.full(len(ids), -1, np.int64)
            pinstr = np.full(len(ids), -1, np.int64)
            pbody[slot], pinstr[slot] = cbody, self._geom_instrument[cgeom]
            pbody[gslot], pinstr[gslot] = gbody, ginstr
            f_owner = np.searchsorted(owners, pbody[carry])
            f_instr = pinstr[carry]
        self.stats.update(candidates=int(cand.size), active=int(self._warm.size),
                          grasped=int(gp.size), iterations=int(iters))
        self.solution = ContactSolution(points=f_pts, forces=f_org, owner=f_owner, stiffness=K,
                                        iterations=iters)

        # 5. the organ: contact and external forces in -> mask, BEM targets, springs
        organ.clear_forces()
        if f_pts.size:                          # split onto the points' coarse face corners
            w = pts.weights[f_pts]
            organ.apply_forces((w[:, :, None] * f_org[:, None, :]).reshape(-1, 3),
                               vertices=pts.corners[f_pts].ravel())
        if self._external is not None:
            organ.apply_forces(self._external[1], particles=self._external[0])
        organ.step(dt)
        #    contact particles sit on the instruments; their neighbours lag with the viscosity
        placed = f_pts[f_pts < self._n_coarse] if self._refined else f_pts
        if placed.size:
            _place_particles(organ, placed, self.point_targets(placed))

        # 6. forces on the instruments: sensors, and xfrc_applied for bodies with dofs
        self.instrument_forces[:] = 0.0
        if f_pts.size:
            np.add.at(self.instrument_forces, f_instr, -f_org @ self.rot.T)
        self._apply_to_bodies(model, data, owners, f_pts, f_org, f_owner, K, dt)

    # -----------------------------------------------------------------------------------------

    def _candidates(self, near_geoms, gpos, gmat, moved, _unused=None):
        """Points that instrument geoms reach, with the direction each is pushed in.

        Each point ``i`` in reach of a geom gets a line ``rest_i + s m_i``, where ``m_i`` points
        from the point towards the geom: minus the geom's outward normal at the point closest
        to the point's current target, taken at the geom's *last* pose (where the point was
        still outside it), and kept fixed while the point stays in contact (so the contact
        problem is linear while a press is held, and a geom that moved through the point in
        one step still pushes it the way it came from). The geom meets the line over
        ``lo <= s <= hi``; the point's current displacement along ``m_i`` is ``un``; it is
        pushed when ``lo < un``: its required displacement from rest along ``-m_i`` is ``-lo``.

        A geom that starts touching from the organ's inner side (``m`` against the rest normal),
        or deeper than :data:`ONSET_TOLERANCE` from a place inside the organ's rest volume
        (where its surface was on the deepest point's line at its last pose, or now at the
        first step), started inside: it is reported in :attr:`inside` and ignored until it no
        longer touches.

        Returns
        -------
        points : (c,) int
        required : (c,) float
            Displacement from rest along ``-m`` (m) the point needs.
        geom : (c,) int
            Slot of the geom reaching deepest below each point.
        un : (c,) float
            Current displacement along ``m`` (m).
        directions : (c, 3) float
            ``m`` per point (organ frame, unit).
        """
        pts = self.points
        prev = self._prev_geom_pose
        out = []
        self.held_contacts = 0
        # broadphase on the coarse targets (the deformed shape): the organ's box first, then the
        # vertices within reach; a point is near when one of its face corners is within reach
        # plus the longest edge
        coarse = self._coarse_targets()
        any_frozen = bool(self._warm.size)
        for k in range(len(gpos)):
            if not near_geoms[k]:
                self._touching[k] = self._inside_geom[k] = False
                continue
            frozen = np.flatnonzero(self._dir_geom == k) if any_frozen else _EMPTY_INT
            # the geom's oriented box (a long shaft's bounding sphere would take in the organ),
            # nothing closer than the slack (a face point is at most an edge length closer to
            # the geom than the nearest of its corners), the points on those faces, their
            # directions and line intervals: compiled (mjbem.coupling._compiled_geometry)
            kind, size = self._geom_type[k], self._geom_size[k]
            slack = CONTACT_MARGIN + moved[k] + self._edge_max
            self._stamp += 1
            near, lo, hi, un, m, skip = self._kernel(
                kind, size, self._half_extents[k], gpos[k], gmat[k], prev is not None,
                prev[0][k] if prev is not None else gpos[k], prev[1][k] if prev is not None else gmat[k],
                slack, not self._touching[k], coarse, self._vp_indptr, self._vp_indices,
                self._t_corners, self._t_weights, pts.rest, pts.normals, self._dir, self._dir_geom,
                frozen, self._mark, self._stamp)
            if skip or near.size == 0:
                self._touching[k] = self._inside_geom[k] = False
                continue
            was = np.isin(near, self._warm)
            hit = np.isfinite(lo) & ((lo - un < CONTACT_MARGIN) | was)
            near, lo, un, m = near[hit], lo[hit], un[hit], m[hit]
            held = self.C.held[near]
            self.held_contacts += int(np.count_nonzero(held & (lo < un)))
            near, lo, un, m = near[~held], lo[~held], un[~held], m[~held]
            pen = un - lo                                   # penetration of the targets (m)
            # in contact: penetrating, or holding points from the last step (a resolved contact
            # has pen = 0 to rounding, which must not look like a new onset every step)
            touching = bool(np.any(pen > 0)) or (self._touching[k] and bool(np.any(np.isin(near, self._warm))))
            if touching and not self._touching[k]:
                j = int(np.argmax(pen))
                if m[j] @ pts.normals[near[j]] < 0.0:
                    # it touches the surface from the organ's inner side
                    self._inside_geom[k] = True
                elif pen[j] <= ONSET_TOLERANCE:
                    self._inside_geom[k] = False
                else:
                    q = pts.rest[near[j]] + lo[j] * m[j]
                    if prev is not None:
                        plo, _ = _line_interval_fast(kind, size, prev[0][k], prev[1][k],
                                               pts.rest[near[j : j + 1]], m[j : j + 1])
                        q = (pts.rest[near[j]] + plo[0] * m[j]) if np.isfinite(plo[0]) else prev[0][k]
                    self._inside_geom[k] = bool(self._inside_rest_volume(q))
            if not touching:
                self._inside_geom[k] = False
            self._touching[k] = touching
            if self._inside_geom[k] or near.size == 0:
                continue
            out.append((near, -lo, np.full(len(near), k), un, m))
        self.inside[:] = False
        self.inside[self._geom_instrument[self._inside_geom]] = True
        if not out:
            return (np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0),
                    np.zeros((0, 3)))
        cand, req, cgeom, un, m = (np.concatenate(x) for x in zip(*out))
        order = np.lexsort((-req, cand))
        cand, req, cgeom, un, m = cand[order], req[order], cgeom[order], un[order], m[order]
        first = np.r_[True, cand[1:] != cand[:-1]]
        return cand[first], req[first], cgeom[first], un[first], m[first]

    def _new_directions(self, k, idx, idx_targets, gpos, gmat, prev):
        """Directions towards geom ``k`` for points not yet in contact with it: minus its
        outward normal closest to each target, at its last pose (else now, else the point's
        rest normal)."""
        kind, size = self._geom_type[k], self._geom_size[k]
        d = np.full((len(idx), 3), np.nan)
        if prev is not None:
            d = _outward_normal_fast(kind, size, prev[0][k], prev[1][k], idx_targets)
        bad = ~np.isfinite(d[:, 0])
        if bad.any():
            d[bad] = _outward_normal_fast(kind, size, gpos[k], gmat[k], idx_targets[bad])
        bad = ~np.isfinite(d[:, 0])
        m = -d
        m[bad] = self.points.normals[idx[bad]]
        return m

    def _inside_rest_volume(self, point) -> bool:
        """Whether a point (organ frame) is inside the organ's rest surface (winding number)."""
        v = np.asarray(self.organ.surfaces.coarse.vertices, dtype=float) - point
        f = np.asarray(self.organ.surfaces.coarse.faces)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
               + np.einsum("ij,ij->i", c, a) * lb)
        winding = np.arctan2(num, den).sum() / (2 * np.pi)
        return winding > 0.5

    def _grasped(self):
        """Grasped points, the body holding each, its position in that body's frame, and the
        grasping instrument."""
        if not self.grasps:
            return (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                    np.zeros(0, np.int64))
        return (np.concatenate([g.points for g in self.grasps]),
                np.concatenate([np.full(len(g.points), g.body) for g in self.grasps]),
                np.concatenate([g.local for g in self.grasps]),
                np.concatenate([np.full(len(g.points), g.instrument) for g in self.grasps]))

    def _update_grasps(self, model, data, targets, cand, req, cgeom, un):
        """Release grasps whose jaws opened; capture tissue that both jaws of a grasper press.

        A grasp holds the coarse vertices of the pressed faces rigidly in the grasper's root
        frame (ArtDefo: prescribed displacements, solved with the contacts); the jaws stop
        closing where they took the tissue (their joint range is narrowed while grasping).
        """
        if not self.grasp_enabled:
            return
        kept = []
        for g in self.grasps:
            if self._opening(data, g.instrument) <= g.opening + GRASP_RELEASE_OPENING:
                kept.append(g)
            else:
                self._restore_stops(model, g)
        self.grasps = kept
        if not self._has_jaws or not cand.size:
            return
        holding = {g.instrument for g in self.grasps}
        body = self._geom_body[cgeom]
        for k, ins in enumerate(self.instruments):
            if ins.jaws is None or k in holding:
                continue
            squeezed = (self._geom_instrument[cgeom] == k) & (req + un > 0) & np.isin(body, ins.jaws)
            touched = set(body[squeezed].tolist())
            if not (ins.jaws[0] in touched and ins.jaws[1] in touched):
                continue
            pts = self.points
            corners = pts.corners[cand[squeezed]][pts.weights[cand[squeezed]] > 0]
            verts = np.unique(corners)
            verts = verts[~self.C.held[verts]] if self._refined else np.unique(cand[squeezed])
            if verts.size == 0:
                continue
            root = ins.root
            world = self.to_world(self.point_targets(verts))
            R = data.xmat[root].reshape(3, 3)
            local = (world - data.xpos[root]) @ R
            grasp = _Grasp(k, verts.astype(np.int64), int(root), local, self._opening(data, k))
            self._narrow_jaw_ranges(model, data, ins, grasp)
            self.grasps.append(grasp)

    @staticmethod
    def _narrow_jaw_ranges(model, data, ins, grasp):
        """Jaws on one hinge or slide joint stop closing at their current position (the held
        tissue): the joint's range is narrowed on the closing side until the release."""
        for jaw in ins.jaws:
            if model.body_jntnum[jaw] != 1:
                continue
            j = int(model.body_jntadr[jaw])
            if model.jnt_type[j] not in (2, 3) or not model.jnt_limited[j]:   # slide, hinge
                continue
            q = float(data.qpos[model.jnt_qposadr[j]])
            lo, hi = (float(x) for x in model.jnt_range[j])
            grasp.stops.append((j, (lo, hi)))
            # the jaws close towards the lower end of the range (0: closed)
            model.jnt_range[j] = (min(max(q, lo), hi), hi)

    @staticmethod
    def _restore_stops(model, grasp):
        for j, rng in grasp.stops:
            model.jnt_range[j] = rng
        grasp.stops = []

    def _opening(self, data, k) -> float:
        """Distance (m) between the centres of a grasper's two jaws' contact geoms."""
        ins = self.instruments[k]
        mine = self._geom_instrument == k
        centres = [data.geom_xpos[self._geoms[mine & (self._geom_body == jaw)]].mean(axis=0)
                   for jaw in ins.jaws]
        return float(np.linalg.norm(centres[0] - centres[1]))


    def _external_displacement(self, ids) -> np.ndarray:
        """Displacement (m, organ frame) of contact points ``ids`` due to the external loads."""
        if self._external is None:
            return np.zeros((len(ids), 3))
        ep, ef = self._external
        resp = self.C.response
        u = resp.displacement(ef, indices=ep)                     # (n, 3), particles = vertices
        pts = self.points
        return np.einsum("pk,pkj->pj", pts.weights[ids], u[pts.corners[ids]])

    def _apply_to_bodies(self, model, data, owners, f_pts, f_org, f_owner, K, dt):
        """Linearly implicit contact wrenches on instrument bodies with dofs (``xfrc_applied``,
        force and torque about the body's centre of mass)."""
        import mujoco

        # remove last step's contribution (users may set their own xfrc_applied too)
        if self._applied_bodies.size:
            np.subtract.at(data.xfrc_applied, self._applied_bodies, self._applied)
        self._applied_bodies, self._applied = np.zeros(0, np.int64), np.zeros((0, 6))
        if not f_pts.size:
            return
        dyn = np.flatnonzero([self._body_has_dofs.get(int(b), False) for b in owners])
        if not dyn.size:
            return
        R = self.rot
        bodies = owners[dyn]
        # wrench on each owner about its centre of mass, world frame
        force = np.zeros((len(owners), 3))
        np.add.at(force, f_owner, -f_org)
        arm = self.point_targets(f_pts) - self.to_organ(data.xipos[owners])[f_owner]
        torque = np.zeros((len(owners), 3))
        np.add.at(torque, f_owner, np.cross(arm, -f_org))
        wrench = np.c_[force @ R.T, torque @ R.T][dyn].ravel()
        nv = model.nv
        J = np.zeros((6 * len(dyn), nv))
        for r, b in enumerate(bodies):
            mujoco.mj_jacBodyCom(model, data, J[6 * r : 6 * r + 3], J[6 * r + 3 : 6 * r + 6], int(b))
        MinvJ = np.zeros_like(J)
        mujoco.mj_solveM(model, data, MinvJ, J)           # rows of J M^-1 (M symmetric)
        A = J @ MinvJ.T
        v = J @ data.qvel
        # what the other forces (actuators, gravity, passive, the user's xfrc) accelerate the
        # bodies by this step, constraints aside: MuJoCo's smooth acceleration, computed now
        # (mj_step2 recomputes both). At rest it is -A w and the applied wrench is exactly w.
        mujoco.mj_fwdActuation(model, data)
        mujoco.mj_fwdAcceleration(model, data)
        a_other = J @ data.qacc_smooth
        dofs = (6 * dyn[:, None] + np.arange(6)).ravel()
        Rb = np.kron(np.eye(2 * len(dyn)), R)              # organ -> world, per 3-vector
        Kw = Rb @ K[np.ix_(dofs, dofs)] @ Rb.T
        applied = implicit_forces(wrench, Kw, A, v, dt, a_other).reshape(-1, 6)
        self._applied = applied
        self._applied_bodies = bodies
        np.add.at(data.xfrc_applied, bodies, applied)


def _box_distance(local, half):
    """Distance (m) from points in a box's frame to the box (0 inside)."""
    out = np.maximum(np.abs(local) - half, 0.0)
    return np.sqrt(np.einsum("ij,ij->i", out, out))


def _half_extents(kind, size):
    """Half extents of a primitive geom's box in its own frame (m)."""
    if kind == 2:
        return np.full(3, size[0])
    if kind == 3:
        return np.array([size[0], size[0], size[1] + size[0]])
    if kind == 5:
        return np.array([size[0], size[0], size[1]])
    return np.asarray(size[:3], dtype=float)


def _tangents(normals):
    """Two unit tangents per normal: ``(g, 2, 3)``, orthonormal with the normal."""
    n = np.asarray(normals, dtype=float).reshape(-1, 3)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    return np.stack([t1, t2], axis=1)


def _has_dofs(model, body) -> bool:
    """Whether a body moves with any joint (its own or an ancestor's)."""
    b = int(body)
    while b > 0:
        if model.body_dofnum[b] > 0:
            return True
        b = int(model.body_parentid[b])
    return False


def _place_particles(organ, particles, positions) -> None:
    """Put contact particles on the instruments: position = their (contact) target, at rest.

    Uses the organ's particle state arrays directly (see the note in the module's report: an
    ``Organ.constrain_particles`` method would make this public).
    """
    x = getattr(organ, "_x", None)
    v = getattr(organ, "_v", None)
    if x is None or v is None:
        return
    x[particles] = positions
    v[particles] = 0.0
    if getattr(organ, "_settled", False):
        organ._settled = False
