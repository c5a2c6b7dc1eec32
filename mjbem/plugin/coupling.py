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
  crossed the point in one step still pushes it the way it came: no tunnelling at 1 m/s); the
  frozen direction holds for the geoms of that body only: another body (the other jaw of a
  grasper) meets the point as a new point, along its own normal (along the first jaw's line
  the second may lie beyond the point and ask for a push through it);
- along the line ``rest + s m`` the geom occupies ``[lo, hi]``: the point's displacement along
  ``-m`` must reach ``-lo`` (small-deformation contact, linear in the displacements), with a
  force ``lambda >= 0`` along ``-m`` (frictionless, never adhesive);
- displacements are linear in the forces through ``C = B Xi M B^T`` (barycentric map, BEM
  compliance, pressure mask: exactly the organ's own operator, :class:`MaskedCompliance`), so
  the touched points solve a small complementarity problem ``A z >= rhs, z >= 0`` with
  ``A_ij = e_i^T C[p_i, p_j] e_j``, by an active set (projected Gauss-Seidel when nearly
  dependent points make the pivots cycle), :func:`solve_contacts`;
- grasping: when both jaws of a grasper press tissue (and its jaw servo is not commanded
  open), the coarse vertices under the jaws' loaded points are held rigidly in the grasper's
  frame (bilateral rows of the same solve), where the contacts left them: with the same other
  loads that reproduces the contact forces that put them there (the BEM is linear and the
  jaws' load lies on the held vertices), so the capture itself makes no force jump. The jaws
  stop where they took the tissue: the joint range is narrowed and, for position servos, so
  is the control range (a joint limit alone is soft, and a servo squeezing into it lets the
  jaw creep past the stop into the tissue it holds). Commanding the servo open of the stop,
  or opening the jaws 1 mm, lets go at once, and the organ recovers with its viscosity;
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

Cost: the per-step path is a handful of compiled calls (``_compiled_geometry()``: ``detect``,
``assemble``, ``capacitance``, ``contacts``, ``loads``; the organ's ``set_load`` and compiled
target update) with no per-step NumPy bookkeeping on small arrays; the capacitance matrix is
reused while the constraint set (points and directions) is unchanged (a held press), and a
geom known to be farther from the organ than it has moved since skips the broadphase. The
broadphase looks vertices up in a grid of their rest positions grown by the largest target
displacement. ``python -m mjbem.bench plugin`` measures it (the paper's Table 2 rows are
:attr:`OrganCoupling.timings`).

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
import time
from types import SimpleNamespace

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
#: A geom whose broadphase found no target within its slack skips the broadphase while the
#: targets are unchanged and it has moved less than the remaining gap (looked for up to this
#: far beyond the slack, m): an organ at rest beside instruments at rest, or moving slowly
#: away from it, costs almost nothing.
CLEAR_MARGIN = 5.0e-3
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
#: ... or when the moving jaw's position servo is commanded this far (m or rad of its joint)
#: open of the stop set at capture: the drive no longer squeezes, the grip is gone.
GRASP_RELEASE_COMMAND = 2.0e-4

#: MuJoCo geom types an instrument's contact geometry may use (mjtGeom values).
SUPPORTED_GEOMS = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}

_NAN = np.nan
_EMPTY_INT = np.zeros(0, np.int64)
_EMPTY_K = np.zeros((0, 0))
_EMPTY_K.flags.writeable = False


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
    from mjbem.plugin import kernels as k

    _GEOMETRY = SimpleNamespace(interval=k.interval, normal=k.normal, detect=k.detect,
                                capacitance=k.capacitance, active_set=k.active_set,
                                contacts=k.contacts, assemble=k.assemble, loads=k.loads,
                                winding=k.winding)
    return _GEOMETRY


_GEOMETRY = None


def _line_interval_fast(kind, size, pos, mat, points, directions):
    """:func:`line_interval`, compiled."""
    interval = _compiled_geometry().interval
    m = len(points)
    lo, hi = np.empty(m), np.empty(m)
    interval(int(kind), np.asarray(size, dtype=float), np.asarray(pos, dtype=float),
             np.asarray(mat, dtype=float).reshape(3, 3), np.ascontiguousarray(points, dtype=float),
             np.ascontiguousarray(directions, dtype=float), lo, hi)
    return lo, hi


def _outward_normal_fast(kind, size, pos, mat, points):
    """:func:`outward_normal`, compiled."""
    normal = _compiled_geometry().normal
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
    ``q``, exactly as :class:`mjbem.organ.organ.Organ` computes targets: the force is split over the
    point's face corners, the part on held corners goes into the support, the rest is spread by
    the pressure mask and multiplied by the BEM compliance. With the mask folded into the
    operator (:meth:`mjbem.bem.operator.Compliance.masked`) a block reads only the rows and columns of
    the touched points' face corners.

    Parameters
    ----------
    response : mjbem.bem.operator.Compliance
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
        self._unit = np.asarray(_unit_operator(response))
        self._E = float(response.young_modulus)
        pos = self._position[points.corners]                       # (p, 3), -1 on held corners
        self._weights = np.where(pos >= 0, points.weights, 0.0)
        self._dof = 3 * np.maximum(pos, 0)[:, :, None] + np.arange(3)   # (p, 3 corners, 3)
        #: (p,) bool: points entirely on held vertices (no compliance: they cannot move)
        self.held = ~(self._weights > 0).any(axis=1)
        self._corners = np.ascontiguousarray(points.corners, dtype=np.int64)
        self._vmark = np.zeros(len(fixed), np.int64)     # scratch of the compiled gather
        self._vslot = np.zeros(len(fixed), np.int64)
        self._stamp = np.zeros(1, np.int64)
        self._kernel = _compiled_geometry().capacitance

    @classmethod
    def of_organ(cls, organ, points: ContactPoints) -> "MaskedCompliance":
        """The operator an :class:`mjbem.organ.organ.Organ` steps with (shared, not copied)."""
        response = getattr(organ, "response", None)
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
        cost grows with the touched area, not with the number of points squared times 81. One
        compiled call (``_compiled_geometry().capacitance``).

        Parameters
        ----------
        points : (c,) int
        directions : (c, 3) float

        Returns
        -------
        A : (c, c) float (m/N)
        """
        points = np.ascontiguousarray(points, dtype=np.int64)
        if len(points) == 0:
            return np.zeros((0, 0))
        if points.min() < 0 or points.max() >= len(self.points):
            raise ValueError(f"points must index the {len(self.points)} contact points")
        directions = np.ascontiguousarray(directions, dtype=float).reshape(len(points), 3)
        return self._kernel(self._unit, self._position, self._corners, self._weights, points,
                            directions, 1.0 / self._E, self._vmark, self._vslot, self._stamp)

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

    Uses :class:`mjbem.bem.operator.Compliance`'s stored array when present (no copy); otherwise builds
    it once from ``compliance.matrix()``.
    """
    unit = getattr(compliance, "unit_operator", None)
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
    rhs = np.ascontiguousarray(rhs, dtype=float)
    uni = np.ascontiguousarray(unilateral, dtype=bool)
    nc = len(rhs)
    A = np.ascontiguousarray(A, dtype=float)
    if A.shape != (nc, nc) or uni.shape != (nc,):
        raise ValueError(f"A must be ({nc}, {nc}) and unilateral ({nc},); got {A.shape}, {uni.shape}")
    has_warm = warm is not None
    warm = np.ascontiguousarray(warm, dtype=bool) if has_warm else uni
    # compiled: regularize (Tikhonov, REGULARIZATION of the mean diagonal), start from the warm
    # set (or the penetrating points), then the active-set loop: solve with the current set,
    # drop adhesive contacts, add penetrating ones (whole blocks for BLOCK_ITERATIONS, then
    # one at a time)
    z, A, active, iterations, gave_up, tol = _compiled_geometry().contacts(
        A, rhs, uni, warm, has_warm, REGULARIZATION, COMPLEMENTARITY_RTOL,
        MAX_ACTIVE_SET_ITERATIONS, BLOCK_ITERATIONS, RANK_RTOL)
    if gave_up:
        # dependent constraints (points close together on one face) can make the pivots
        # cycle: finish with projected Gauss-Seidel from the current forces, which
        # converges for a positive semi-definite A whatever its rank
        z = _pgs(A, rhs, uni, np.where(uni, np.maximum(z, 0.0), z), PGS_SWEEPS, tol)
        active = ~uni | (z > 0)
        z = np.where(active, z, 0.0)
        z[uni] = np.maximum(z[uni], 0.0)

    nb = 0 if G is None else G.shape[1]
    K = _EMPTY_K if nb == 0 else np.zeros((nb, nb))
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
    # (actuator, original ctrlrange, original ctrllimited, ctrl at the stop, joint per ctrl)
    ctrl_stops: list = dataclasses.field(default_factory=list)


class OrganCoupling:
    """Instrument contacts with one organ inside a MuJoCo model.

    The organ lives in its own frame (its model's coordinates, where its compliance was
    computed); ``pos`` and ``rot`` place it in the world. Contacts are solved in the organ frame;
    forces and positions handed to MuJoCo are in the world frame.

    Parameters
    ----------
    organ : mjbem.organ.organ.Organ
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
    timings : dict of str -> float
        Seconds the last :meth:`step` spent per part (the paper's Table 2 rows): ``contact
        detection``, ``capacitance solve``, ``BEM product``, ``springs``, ``forces to MuJoCo``.
    stats : dict
        The last step's ``candidates``, ``active`` points, ``grasped`` points, active-set
        ``iterations`` and whether the capacitance matrix was reused (``matrix_reused``).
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
        # particles are the coarse vertices (mjbem.surfaces.build' convention), else the particles.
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
        self._kernels = _compiled_geometry()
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
        # per-step arrays, allocated once (the compiled detection writes into them)
        ng, npts = len(self._geoms), len(self.points)
        self._kinds = np.asarray(self._geom_type, dtype=np.int64)
        self._body_dofs = np.zeros(model.nbody, dtype=bool)
        for b in range(model.nbody):
            self._body_dofs[b] = _has_dofs(model, b)
        self._jaw_geom = np.zeros(ng, dtype=bool)          # geoms on a grasper's jaw bodies
        for k, ins in enumerate(self.instruments):
            if ins.jaws is not None:
                self._jaw_geom |= (self._geom_instrument == k) & np.isin(self._geom_body, ins.jaws)
        self._held_points = np.ascontiguousarray(self.C.held)
        self._rest_v = np.ascontiguousarray(surfaces.coarse.vertices, dtype=float)
        self._rest_f = np.ascontiguousarray(surfaces.coarse.faces, dtype=np.int64)
        self._mark = np.zeros(npts, np.int64)
        self._slot = np.zeros(npts, np.int64)
        self._stamp = np.zeros(1, np.int64)
        self._vbuf = np.zeros(n if self._refined else len(self.points), np.int64)
        self._pbuf = np.zeros(npts, np.int64)
        cap = max(1, ng * npts)
        self._b_p, self._b_g = np.zeros(cap, np.int64), np.zeros(cap, np.int64)
        self._b_lo, self._b_un, self._b_m = np.zeros(cap), np.zeros(cap), np.zeros((cap, 3))
        self._gpos, self._gmat = np.zeros((ng, 3)), np.zeros((ng, 3, 3))
        self._ppos, self._pmat = np.zeros((ng, 3)), np.zeros((ng, 3, 3))
        self._zeros3 = np.zeros((0, 3))
        self._bounds = np.zeros(7)                          # targets' box and max displacement
        self._bounds_revision = None
        self._empty1 = np.zeros(0)
        self._grid = _rest_grid(np.asarray(rest if not self._refined else cv, dtype=float),
                                self._edge_max)
        self.timings = {}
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
        self._has_prev = False
        self._bounds_revision = None
        self._clear = np.zeros(g, bool)                     # geoms known to be far (see detect)
        self._clear_pose = np.zeros((g, 13))
        self._touching = np.zeros(g, bool)
        self._inside_geom = np.zeros(g, bool)
        self.inside = np.zeros(len(self.instruments), bool)
        self.grasps: list[_Grasp] = []
        self.instrument_forces = np.zeros((len(self.instruments), 3))
        self.solution = None
        self.held_contacts = 0
        self._warm = np.zeros(0, np.int64)
        self._dir = np.zeros((len(self.points), 3))          # frozen push directions (m)
        self._dir_geom = np.full(len(self.points), -1, np.int64)
        self._external = None
        self._applied_bodies = np.zeros(0, np.int64)
        self._applied = np.zeros((0, 6))
        self._A_key = None                                  # (points, e) behind the cached A
        self._A = None
        self.stats = {"candidates": 0, "active": 0, "grasped": 0, "iterations": 0,
                      "matrix_reused": False}

    def set_external_forces(self, particles=None, forces=None) -> None:
        """Loads on the organ other than the instruments': forces (N, world frame) at particles,
        e.g. MuJoCo contacts of other bodies with the collision surface. Held until replaced;
        ``None`` clears them."""
        if particles is None or len(particles) == 0:
            self._external = None
            return
        f = np.asarray(forces, dtype=float).reshape(-1, 3) @ self.rot   # world -> organ frame
        self._external = (np.asarray(particles, dtype=np.int64), f)

    def _coarse_targets(self) -> np.ndarray:
        """(n, 3) targets of the coarse vertices (refined points), or of the particles."""
        t = self.organ.particle_targets
        return t[: self._n_coarse] if self._refined else t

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
        ``mj_step2``, or before ``mj_step`` for RK4 models, see :mod:`mjbem.plugin.scene`): contacts, organ load and ``organ.step(dt)``, contact particles on the
        instruments, ``data.xfrc_applied`` of instrument bodies with dofs, ``instrument_forces``.

        :attr:`timings` holds the seconds each part took (the paper's Table 2 rows):
        ``contact detection``, ``capacitance solve`` (constraints, matrix, active set), ``BEM
        product`` (load -> targets), ``springs``, ``forces to MuJoCo``.
        """
        clock = time.perf_counter
        t0 = clock()
        organ, pts = self.organ, self.points
        if self.C.young_modulus != organ.material.young_modulus:   # material changed
            self.C = MaskedCompliance.of_organ(organ, pts)
            self._A_key = None

        # 1-2. instrument geoms in the organ frame; candidates, the direction each is pushed in,
        #      and their required displacement (one compiled call)
        cand, req, cgeom, un, mdir = self._candidates(data)
        t1 = clock()
        # nothing touched, held or loaded: an untouched organ costs (almost) nothing
        if not cand.size and not self.grasps and not self._warm.size and self._external is None:
            if self.solution is None or self.solution.points.size:
                organ.clear_forces()
                self.solution = ContactSolution(_EMPTY_INT, self._zeros3, _EMPTY_INT,
                                                np.zeros((0, 0)), 0)
                self.instrument_forces[:] = 0.0
                self.stats.update(candidates=0, active=0, grasped=0, iterations=0)
                self._apply_to_bodies(model, data, _EMPTY_INT, _EMPTY_INT, None, None, None, dt,
                                      False)
            t2 = clock()
            organ.step(dt)
            t3 = clock()
            self._record(t1 - t0, 0.0, 0.0, organ, t3 - t2, 0.0, 0.0)
            return

        # 3. grasps: capture tissue both jaws press, release when the jaws open. The grasped
        #    vertices follow the grasper rigidly; its own contacts are left to the grasp.
        if self.grasps or self._jaw_geom[cgeom].any():
            self._update_grasps(model, data, None, cand, req, cgeom, un)
        if self.grasps:
            gp, gbody, glocal, ginstr = self._grasped()
            keep = ~np.isin(self._geom_instrument[cgeom], ginstr) & ~np.isin(cand, gp)
            cand, req, cgeom, mdir = cand[keep], req[keep], cgeom[keep], mdir[keep]
            gtarget = self.to_organ(data.xpos[gbody] + np.einsum(
                "gij,gj->gi", data.xmat[gbody].reshape(-1, 3, 3), glocal))
        else:
            gp = gbody = ginstr = _EMPTY_INT
            gtarget = self._zeros3

        # 4. capacitance solve on the touched points: each point's displacement from rest
        #    along e = -m must reach the geom's surface on its line (less what the external
        #    loads give); a grasped point's tangential displacement is the jaw's.
        if self._external is not None:
            u_c, u_g = self._external_displacement(cand), self._external_displacement(gp)
        else:
            u_c = u_g = self._zeros3 if not cand.size else np.zeros((len(cand), 3))
            if gp.size:
                u_g = np.zeros((len(gp), 3))
        k = self._kernels
        point, e, rhs, uni, owners, own, G, dynamic, warm = k.assemble(
            cand, req, cgeom, mdir, u_c, gp, gbody, gtarget, u_g, pts.rest, self._geom_body,
            self._body_dofs, self._dir_geom, self._coarse_targets(), self._t_corners,
            self._t_weights, data.xipos, self.pos, self.rot)
        # the previous step's contacts let go of their directions; the new ones are kept below
        self._dir_geom[self._warm] = -1
        self._warm = _EMPTY_INT
        iters = 0
        f_pts, f_org, f_owner = _EMPTY_INT, self._zeros3, _EMPTY_INT
        nodes, nodal = _EMPTY_INT, self._zeros3
        instrument = np.zeros((len(self.instruments), 3))
        K = np.zeros((6 * len(owners), 6 * len(owners)))
        if len(rhs):
            A = self._constraint_matrix(point, e)
            z, Kd, iters, active = solve_contacts(A, rhs, uni, G if dynamic else None, warm=warm)
            if dynamic:
                K = Kd
            ac = active[: len(cand)]
            self._warm = cand[ac]
            # directions stay fixed while a point is in contact
            self._dir_geom[self._warm] = cgeom[ac]
            self._dir[self._warm] = mdir[ac]
            # forces on the organ per point (N), split onto the points' coarse face corners
            f_pts, f_org, f_owner, _, nodes, nodal, instrument = k.loads(
                cand, cgeom, mdir, gp, gbody, ginstr, z, self._geom_body, self._geom_instrument,
                owners, self._t_corners if not self._refined else pts.corners, pts.weights,
                len(self.instruments))
        self.stats.update(candidates=int(cand.size), active=int(self._warm.size),
                          grasped=int(gp.size), iterations=int(iters))
        self.solution = ContactSolution(points=f_pts, forces=f_org, owner=f_owner, stiffness=K,
                                        iterations=iters)
        t2 = clock()

        # 5. the organ: contact and external forces in -> mask, BEM targets, springs
        if self._refined and hasattr(organ, "set_load"):
            organ.set_load(nodes, nodal)            # distinct, sorted coarse vertices
        else:
            organ.clear_forces()
            if f_pts.size:
                if self._refined:
                    organ.apply_forces(nodal, vertices=nodes)
                else:
                    organ.apply_forces(f_org, particles=f_pts)
        if self._external is not None:
            organ.apply_forces(self._external[1], particles=self._external[0])
        t3 = clock()
        organ.step(dt)
        t4 = clock()
        #    contact particles sit on the instruments; their neighbours lag with the viscosity
        placed = f_pts[f_pts < self._n_coarse] if self._refined else f_pts
        if placed.size:
            organ.place_particles(placed, self.point_targets(placed))
        t5 = clock()

        # 6. forces on the instruments: sensors, and xfrc_applied for bodies with dofs
        np.matmul(instrument, self.rot.T, out=self.instrument_forces)
        self._apply_to_bodies(model, data, owners, f_pts, f_org, f_owner, K, dt, dynamic)
        self._record(t1 - t0, t2 - t1, t3 - t2, organ, t4 - t3, t5 - t4, clock() - t5)

    def _record(self, detection, solve, load, organ, organ_s, placing, forces) -> None:
        """:attr:`timings` of the last step (s): the load handed to the organ and its target
        update are the BEM product; its spring update and the contact particles placed on
        the instruments are the springs."""
        targets = organ.step_timings.get("targets", 0.0) if hasattr(organ, "step_timings") else 0.0
        self.timings = {"contact detection": detection, "capacitance solve": solve,
                        "BEM product": load + targets,
                        "springs": max(organ_s - targets, 0.0) + placing,
                        "forces to MuJoCo": forces}

    def _constraint_matrix(self, points, e) -> np.ndarray:
        """:meth:`MaskedCompliance.constraint_matrix`, reused while the constraint set (points
        and directions, bit for bit) is the one behind the last matrix (a held press)."""
        key = self._A_key
        if (key is not None and key[0].shape == points.shape and np.array_equal(key[0], points)
                and np.array_equal(key[1], e)):
            self.stats["matrix_reused"] = True
            return self._A
        C = self.C
        self._A = C._kernel(C._unit, C._position, C._corners, C._weights, points, e, 1.0 / C._E,
                            C._vmark, C._vslot, C._stamp)
        self._A_key = (points, e)
        self.stats["matrix_reused"] = False
        return self._A

    # -----------------------------------------------------------------------------------------

    def _candidates(self, data):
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

        Broadphase on the coarse targets (the deformed shape): the organ's box first, then the
        vertices within reach; a point is near when one of its face corners is within reach
        plus the longest edge. All of it is one compiled call
        (``_compiled_geometry().detect``); the geoms' poses in the organ frame are left in
        ``_gpos`` / ``_gmat`` and become the next step's "last pose".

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
        has_prev = self._has_prev
        revision = getattr(self.organ, "targets_revision", None)
        recompute = revision is None or revision != self._bounds_revision
        self._bounds_revision = revision
        cand, req, cgeom, un, m, held = self._kernels.detect(
            self._geoms, self._kinds, self._geom_size, self._half_extents, data.geom_xpos,
            data.geom_xmat, self.pos, self.rot, has_prev, self._ppos, self._pmat,
            self._coarse_targets(), recompute, self._bounds, self._grid[0], self._grid[1],
            self._grid[2], self._grid[3],
            self._grid[4], self._grid[5], self._vp_indptr, self._vp_indices, self._t_corners,
            self._t_weights, pts.rest, pts.normals, self._held_points, self._dir, self._dir_geom,
            self._warm, self._touching, self._inside_geom, self._edge_max, CONTACT_MARGIN,
            ONSET_TOLERANCE, self._rest_v, self._rest_f, self._mark, self._slot, self._stamp,
            self._vbuf, self._pbuf, self._b_p, self._b_lo, self._b_un, self._b_m, self._b_g,
            self._gpos, self._gmat, self._clear, self._clear_pose, CLEAR_MARGIN, self._geom_body)
        # this step's poses are the next step's last poses
        self._gpos, self._ppos = self._ppos, self._gpos
        self._gmat, self._pmat = self._pmat, self._gmat
        self._has_prev = True
        self.held_contacts = int(held)
        if self._inside_geom.any() or self.inside.any():
            self.inside[:] = False
            self.inside[self._geom_instrument[self._inside_geom]] = True
        return cand, req, cgeom, un, m

    @property
    def _prev_geom_pose(self):
        """The geoms' poses in the organ frame at the last step, ``(pos (g, 3), mat (g, 3, 3))``,
        or None before the first step."""
        return (self._ppos, self._pmat) if self._has_prev else None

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
        closing where they took the tissue (their joint range and their position servos'
        control range are narrowed while grasping, :meth:`_narrow_jaw_ranges`).

        The vertices are held at their current targets, those under the squeezed points and
        under every point the jaws loaded at the last step: the targets are the BEM's answer
        to the last step's loads, so holding them there with the other loads unchanged gives
        back the same nodal forces (no jump at the capture; the grip then changes with the
        grasper's motion only). A grasp ends when the jaws open :data:`GRASP_RELEASE_OPENING`
        beyond their capture distance, or when a jaw servo is commanded open of its stop by
        :data:`GRASP_RELEASE_COMMAND` (at once: the drive no longer squeezes); no grasp is
        taken while a servo is commanded open (no regrip while the jaws open).
        """
        if not self.grasp_enabled:
            return
        kept = []
        for g in self.grasps:
            opened = self._opening(data, g.instrument) > g.opening + GRASP_RELEASE_OPENING
            commanded = any((float(data.ctrl[a]) - c) * slope > GRASP_RELEASE_COMMAND
                            for a, _, _, c, slope in g.ctrl_stops)
            if not (opened or commanded):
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
            if self._servo_opens(model, data, ins):         # opening: no grip (nor regrip)
                continue
            # the held vertices: those under the squeezed points and under every point the jaws
            # loaded at the last step, so that all of the jaws' load moves onto the grasp
            loaded = squeezed | ((self._geom_instrument[cgeom] == k) & np.isin(body, ins.jaws)
                                 & np.isin(cand, self._warm))
            pts = self.points
            corners = pts.corners[cand[loaded]][pts.weights[cand[loaded]] > 0]
            verts = np.unique(corners)
            verts = verts[~self.C.held[verts]] if self._refined else np.unique(cand[loaded])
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
        tissue) until the release.

        Two stops, both on the closing side (towards the lower end of the joint's range, 0:
        closed): the joint's range is narrowed, and the control range of each position servo
        on the joint (fixed gain, affine bias with position feedback) is narrowed to the
        control that holds the jaw there. The joint limit alone is soft (MuJoCo's default
        ``solref`` / ``solimp``): a servo commanded shut keeps pushing into it, and the jaw
        creeps past the stop by a fraction of a mm to more than a mm at 10 ms steps, into the
        tissue it holds (which is held in the grasper's root frame, not the jaw's). With the
        servo's command clamped at the stop (MuJoCo clamps ``ctrl`` to ``ctrlrange``) the
        drive holds the jaw there itself, at any timestep, and commanding it open of the stop
        releases the grasp at once (:data:`GRASP_RELEASE_COMMAND`).
        """
        for j, stop, a, c, slope in OrganCoupling._jaw_servos(model, data, ins):
            if a < 0:
                lo, hi = (float(x) for x in model.jnt_range[j])
                grasp.stops.append((j, (lo, hi)))
                model.jnt_range[j] = (stop, hi)
            else:
                clo, chi = (float(x) for x in model.actuator_ctrlrange[a])
                limited = bool(model.actuator_ctrllimited[a])
                if not limited:
                    clo, chi = -np.inf, np.inf
                grasp.ctrl_stops.append((a, tuple(model.actuator_ctrlrange[a]), limited, c, slope))
                model.actuator_ctrllimited[a] = 1
                if slope > 0:                                  # closing lowers the command
                    model.actuator_ctrlrange[a] = (min(max(c, clo), chi), chi)
                else:
                    model.actuator_ctrlrange[a] = (clo, max(min(c, chi), clo))

    @staticmethod
    def _jaw_servos(model, data, ins):
        """The grasper's jaw joints (one limited slide or hinge per jaw body) at their current
        position ``q`` (clipped to the range), each as ``(joint, q, -1, nan, nan)`` followed by
        its position servos ``(joint, q, actuator, ctrl holding q, joint travel per ctrl)``."""
        out = []
        for jaw in ins.jaws:
            if model.body_jntnum[jaw] != 1:
                continue
            j = int(model.body_jntadr[jaw])
            if model.jnt_type[j] not in (2, 3) or not model.jnt_limited[j]:   # slide, hinge
                continue
            lo, hi = (float(x) for x in model.jnt_range[j])
            q = min(max(float(data.qpos[model.jnt_qposadr[j]]), lo), hi)
            out.append((j, q, -1, _NAN, _NAN))
            for a in range(model.nu):
                if model.actuator_trntype[a] != 0 or model.actuator_trnid[a, 0] != j:
                    continue
                gain, bias = model.actuator_gainprm[a], model.actuator_biasprm[a]
                gear = float(model.actuator_gear[a, 0])
                if (model.actuator_gaintype[a] != 0 or model.actuator_biastype[a] != 1
                        or not gain[0] > 0 or not bias[1] < 0 or gear == 0.0):
                    continue                                   # not a position servo
                # the servo's equilibrium: gain c + b0 + b1 gear q = 0
                c = -(bias[0] + bias[1] * gear * q) / gain[0]
                out.append((j, q, a, c, -gain[0] / (bias[1] * gear)))
        return out

    @staticmethod
    def _servo_opens(model, data, ins) -> bool:
        """Whether a jaw's position servo is commanded open of the jaw's current position by
        more than :data:`GRASP_RELEASE_COMMAND` (the drive does not squeeze: no capture)."""
        return any((float(data.ctrl[a]) - c) * slope > GRASP_RELEASE_COMMAND
                   for _, _, a, c, slope in OrganCoupling._jaw_servos(model, data, ins) if a >= 0)

    @staticmethod
    def _restore_stops(model, grasp):
        for j, rng in grasp.stops:
            model.jnt_range[j] = rng
        for a, rng, limited, _, _ in grasp.ctrl_stops:
            model.actuator_ctrlrange[a] = rng
            model.actuator_ctrllimited[a] = int(limited)
        grasp.stops = []
        grasp.ctrl_stops = []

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

    def _apply_to_bodies(self, model, data, owners, f_pts, f_org, f_owner, K, dt, dynamic):
        """Linearly implicit contact wrenches on instrument bodies with dofs (``xfrc_applied``,
        force and torque about the body's centre of mass)."""
        import mujoco

        # remove last step's contribution (users may set their own xfrc_applied too)
        if self._applied_bodies.size:
            np.subtract.at(data.xfrc_applied, self._applied_bodies, self._applied)
            self._applied_bodies, self._applied = _EMPTY_INT, np.zeros((0, 6))
        if not f_pts.size or not dynamic:
            return
        dyn = np.flatnonzero(self._body_dofs[owners])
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


def _rest_grid(rest, edge):
    """A uniform grid of rest points for the broadphase: ``(rest (n, 3), lower corner (3,),
    cell size, cells per axis (3,), CSR start (cells + 1,), point ids by cell)``; cells about
    twice the longest coarse edge (a few points per cell)."""
    rest = np.ascontiguousarray(rest, dtype=float)
    lo, hi = rest.min(axis=0), rest.max(axis=0)
    h = max(2.0 * float(edge), float(np.max(hi - lo)) / 64.0, 1e-9)
    dims = np.maximum(np.floor((hi - lo) / h).astype(np.int64) + 1, 1)
    cell = np.floor((rest - lo) / h).astype(np.int64)
    cell = np.minimum(cell, dims - 1)
    flat = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(flat, kind="stable").astype(np.int64)
    start = np.zeros(int(np.prod(dims)) + 1, np.int64)
    np.add.at(start, flat + 1, 1)
    return rest, lo, float(h), dims, np.cumsum(start), order


def _half_extents(kind, size):
    """Half extents of a primitive geom's box in its own frame (m)."""
    if kind == 2:
        return np.full(3, size[0])
    if kind == 3:
        return np.array([size[0], size[0], size[1] + size[0]])
    if kind == 5:
        return np.array([size[0], size[0], size[1]])
    return np.asarray(size[:3], dtype=float)


def _has_dofs(model, body) -> bool:
    """Whether a body moves with any joint (its own or an ancestor's)."""
    b = int(body)
    while b > 0:
        if model.body_dofnum[b] > 0:
            return True
        b = int(model.body_parentid[b])
    return False
