"""Coupling an organ to MuJoCo instruments: contacts in, deformed surface and forces out.

Why not MuJoCo's own contacts
-----------------------------
The explicit loop *MuJoCo contact force -> BEM displacement -> move the surface -> new contact
force* is a feedback loop through the organ's spring layer. With a contact stiffness ``K_c``
(MuJoCo's, mass-normalized and soft) in series with the organ's compliance ``c`` at the contact,
the surface particle obeys ``x'' + d x' + k (1 + G) x = k G x_tool`` with ``G = K_c c``: the
static force is ``x_tool / (c + 1 / K_c)`` (3 % accuracy needs ``G > 33``) while the damping
ratio falls as ``zeta / sqrt(1 + G)`` (0.47 -> 0.08): accurate contacts ring, damped contacts
sink into the contact. ``mjbem.bench.plugin`` measures both (see the README there).

Prescribed-displacement contact (ArtDefo capacitance)
-----------------------------------------------------
Instead, the plugin resolves instrument contacts itself, exactly, on the organ's elastic target
shape, and hands MuJoCo only the result:

- every contact point (a particle of the organ, on a coarse face with barycentric weights ``b``)
  that an instrument geom reaches along the particle's rest normal ``n`` must be indented by at
  least the depth of the instrument's surface there; the force on it acts along ``-n`` with
  magnitude ``lambda >= 0`` (frictionless, never adhesive);
- the indentation is linear in the forces through the masked compliance
  ``C = B Xi M B^T`` (barycentric map ``B``, BEM compliance ``Xi``, pressure mask ``M``), so the
  touched points satisfy the small linear complementarity problem
  ``W lambda >= g, lambda >= 0, lambda . (W lambda - g) = 0`` with ``W = N^T C_SS N``,
  solved by an active set (points that would pull are dropped, points that would penetrate are
  added, re-solved); grasped points have their full 3-D displacement prescribed by the jaw they
  are held by and carry any force (the same solve, ``3 x 3`` blocks);
- the forces are the BEM's own answer for that indentation, with no contact softness in series:
  a kinematic (mocap) instrument pressed to a depth feels exactly the BEM force, at any
  timestep and any Young's modulus, and nothing oscillates (nothing feeds back through the
  spring layer). The organ's particles follow the resulting targets with their viscosity; the
  particles in contact are placed on the instrument.

Instruments with degrees of freedom (jaws on hinges, a probe on a slide) get the force through
``xfrc_applied`` in linearly implicit form: with the contact stiffness ``K = -dF/dx`` (from the
same active set) and the inverse inertia ``A = J M^-1 J^T`` at the application points,
``F_applied = (I + dt^2 K A)^-1 (F - dt K v)``: backward Euler on the contact spring, stable for
any stiffness and step, equal to ``F`` at rest.

Data flow of :meth:`OrganCoupling.step` (top to bottom, once per MuJoCo step)::

    instrument geoms at their current pose                     data.geom_xpos / geom_xmat
      -> candidate contact points near each geom               bounding spheres, targets
      -> required indentation along each point's rest normal   line / primitive intersection
      -> grasp bookkeeping (capture when both jaws squeeze, release when they open)
      -> capacitance solve on the touched points               active set, C_SS small and dense
      -> forces on the organ  -> Organ.apply_forces -> Organ.step(dt): mask, BEM, springs
      -> contact particles placed on the instruments (viscous lag elsewhere)
      -> forces on the instruments  -> xfrc_applied (linearly implicit) and the force sensors
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

__all__ = [
    "line_interval",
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
MAX_ACTIVE_SET_ITERATIONS = 50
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


def solve_contacts(C, normals, required, owner, grasp_points=None, grasp_displacement=None,
                   grasp_owner=None, n_owners=0, warm=None):
    """Frictionless unilateral contacts plus bilateral grasps, by the capacitance method.

    Parameters
    ----------
    C : (3 m, 3 m) float
        Masked compliance between all candidate and grasped points (m/N): the ``m_c``
        candidates first, then the ``m_g`` grasped points.
    normals : (m_c, 3) float
        Outward unit normals of the candidates.
    required : (m_c,) float
        Required inward displacement along ``-normal`` (m), beyond what the other loads
        already give; negative: clearance.
    owner : (m_c,) int
        Owner (instrument geom / body slot) of each candidate, in ``[0, n_owners)``.
    grasp_points, grasp_displacement, grasp_owner : optional
        Grasped points are the last ``m_g`` rows of ``C``; ``grasp_displacement (m_g, 3)`` is
        their prescribed displacement beyond the other loads (m), ``grasp_owner (m_g,)``.
    n_owners : int
    warm : (m_c,) bool, optional
        Initial active set (e.g. last step's).

    Returns
    -------
    lam : (m_c,) float
        Normal force magnitudes (N), zero on inactive candidates.
    fg : (m_g, 3) float
        Forces on grasped points (N).
    stiffness : (3 n_owners, 3 n_owners) float
        ``-dF/dx``: how the total force on each owner changes when an owner translates (N/m).
    iterations : int
    """
    mc = len(required)
    mg = 0 if grasp_displacement is None else len(grasp_displacement)
    # Generalized directions: a contact pushes the organ along -n, a grasp in x, y, z.
    D = np.zeros((3 * (mc + mg), mc + 3 * mg))
    for i in range(mc):
        D[3 * i : 3 * i + 3, i] = -normals[i]
    for j in range(mg):
        D[3 * (mc + j) : 3 * (mc + j) + 3, mc + 3 * j : mc + 3 * j + 3] = np.eye(3)
    A = D.T @ C @ D
    if A.size:
        A += np.eye(len(A)) * (REGULARIZATION * np.mean(np.abs(np.diag(A))))
    rhs = np.concatenate([required, np.zeros(0) if mg == 0 else np.asarray(grasp_displacement).ravel()])
    tol = COMPLEMENTARITY_RTOL * max(1e-12, float(np.max(np.abs(rhs))) if rhs.size else 0.0)

    active = np.zeros(mc, bool) if warm is None else warm.copy()
    active &= required > -np.inf
    if not active.any():
        active = required > 0
    grasp = np.ones(3 * mg, bool)
    z = np.zeros(mc + 3 * mg)
    iterations = 0
    while True:
        sel = np.concatenate([active, grasp])
        z[:] = 0.0
        if sel.any():
            z[sel] = np.linalg.solve(A[np.ix_(sel, sel)], rhs[sel])
        lam = z[:mc]
        neg = active & (lam < 0)
        slack = A[:mc] @ z - rhs[:mc]
        viol = ~active & (slack < -tol)
        if not neg.any() and not viol.any():
            break
        iterations += 1
        if iterations > MAX_ACTIVE_SET_ITERATIONS:
            lam[lam < 0] = 0.0  # keep what we have: never adhesive
            break
        if neg.any():  # drop the most adhesive point first, then re-solve
            active[np.flatnonzero(neg)[np.argmin(lam[neg])]] = False
        else:          # add the most penetrating point
            active[np.flatnonzero(viol)[np.argmin(slack[viol])]] = True
    lam = np.where(active, z[:mc], 0.0)
    z[:mc] = lam
    fg = z[mc:].reshape(mg, 3)

    # Stiffness -dF/dx with the active set frozen: owner o translating by dx raises the
    # required indentation of its contacts by -n . dx and moves its grasped points by dx.
    K = np.zeros((3 * n_owners, 3 * n_owners))
    sel = np.concatenate([active, grasp])
    if n_owners and sel.any():
        E = np.zeros((mc + 3 * mg, 3 * n_owners))   # d rhs / dx
        T = np.zeros((3 * n_owners, mc + 3 * mg))   # force on owners = T z
        for i in np.flatnonzero(active):
            o = owner[i]
            E[i, 3 * o : 3 * o + 3] = -normals[i]
            T[3 * o : 3 * o + 3, i] = normals[i]
        for j in range(mg):
            o = grasp_owner[j]
            E[mc + 3 * j : mc + 3 * j + 3, 3 * o : 3 * o + 3] = np.eye(3)
            T[3 * o : 3 * o + 3, mc + 3 * j : mc + 3 * j + 3] = -np.eye(3)
        dz = np.zeros((mc + 3 * mg, 3 * n_owners))
        dz[sel] = np.linalg.solve(A[np.ix_(sel, sel)], E[sel])
        K = -(T @ dz)
    return lam, fg, K, iterations, active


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


@dataclasses.dataclass
class _Grasp:
    instrument: int
    points: np.ndarray        # (g,) contact point ids
    bodies: np.ndarray        # (g,) body each point is held by
    local: np.ndarray         # (g, 3) position in that body's frame (m)
    opening: float            # jaw distance at capture (m)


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
        self.points = ContactPoints.from_mesh(surfaces.coarse.vertices, surfaces.coarse.faces,
                                              surfaces.particles.face, surfaces.particles.barycentric)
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
        self._geom_body = np.asarray(model.geom_bodyid[self._geoms], dtype=np.int64)
        self._body_has_dofs = {int(b): _has_dofs(model, b) for b in np.unique(self._geom_body)}
        self._rest_lo = self.points.rest.min(axis=0)
        self._rest_hi = self.points.rest.max(axis=0)
        self.reset()

    # -----------------------------------------------------------------------------------------
    # state
    # -----------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget contacts, grasps, external loads and reports (the organ resets itself)."""
        g = len(self._geoms)
        self._prev_geom_pos = None
        self._touching = np.zeros(g, bool)
        self._inside_geom = np.zeros(g, bool)
        self.inside = np.zeros(len(self.instruments), bool)
        self.grasps: list[_Grasp] = []
        self.instrument_forces = np.zeros((len(self.instruments), 3))
        self.solution = None
        self.held_contacts = 0
        self._warm = np.zeros(0, np.int64)
        self._external = None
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
        targets = organ.particle_targets                        # elastic shape, organ frame

        # 1. instrument geoms in the organ frame, and how far each moved since the last step
        gpos = self.to_organ(data.geom_xpos[self._geoms])
        gmat = np.einsum("ji,gjk->gik", self.rot, data.geom_xmat[self._geoms].reshape(-1, 3, 3))
        moved = (np.zeros(len(gpos)) if self._prev_geom_pos is None
                 else np.linalg.norm(gpos - self._prev_geom_pos, axis=1))
        self._prev_geom_pos = gpos

        # 2. candidates and their required indentation along the rest normal
        grasped = np.zeros(len(pts), bool)
        for g in self.grasps:
            grasped[g.points] = True
        cand, req, cgeom, un = self._candidates(targets, gpos, gmat, moved, grasped)

        # 3. grasps: capture points squeezed by both jaws, release when the jaws open
        self._update_grasps(data, targets, cand, req, cgeom, un)
        gp, gbody, glocal = self._grasped()
        if gp.size:
            keep = ~np.isin(cand, gp)
            cand, req, cgeom = cand[keep], req[keep], cgeom[keep]
        gtarget = self.to_organ(data.xpos[gbody] + np.einsum(
            "gij,gj->gi", data.xmat[gbody].reshape(-1, 3, 3), glocal))

        # 4. capacitance solve on the touched points: the inward normal displacement from rest
        #    must reach the geom's lower surface on the point's line (less what the external
        #    loads give); grasped points go where their jaw holds them.
        cbody = self._geom_body[cgeom]
        owners = np.unique(np.r_[cbody, gbody]).astype(np.int64)
        ids = np.r_[cand, gp].astype(np.int64)
        f_pts, f_org, f_owner, f_instr = (np.zeros(0, np.int64), np.zeros((0, 3)),
                                          np.zeros(0, np.int64), np.zeros(0, np.int64))
        K = np.zeros((3 * len(owners), 3 * len(owners)))
        iters = 0
        if ids.size:
            Cb = self.C.block(ids, ids)
            u_ext = self._external_displacement(ids)
            nc = len(cand)
            nrm = pts.normals[cand]
            required = req + np.einsum("ij,ij->i", nrm, u_ext[:nc])
            gdisp = gtarget - pts.rest[gp] - u_ext[nc:]
            lam, fg, K, iters, active = solve_contacts(
                Cb, nrm, required, np.searchsorted(owners, cbody),
                grasp_displacement=gdisp, grasp_owner=np.searchsorted(owners, gbody),
                n_owners=len(owners), warm=np.isin(cand, self._warm))
            self._warm = cand[active]
            act = np.flatnonzero(lam > 0)
            f_pts = np.r_[cand[act], gp].astype(np.int64)
            f_org = np.r_[-lam[act, None] * nrm[act], fg]
            f_owner = np.searchsorted(owners, np.r_[cbody[act], gbody])
            f_instr = np.r_[self._geom_instrument[cgeom[act]],
                            [g.instrument for g in self.grasps for _ in g.points]].astype(np.int64)
        else:
            self._warm = np.zeros(0, np.int64)
        self.stats.update(candidates=int(cand.size), active=int(f_pts.size - gp.size),
                          grasped=int(gp.size), iterations=int(iters))
        self.solution = ContactSolution(points=f_pts, forces=f_org, owner=f_owner, stiffness=K,
                                        iterations=iters)

        # 5. the organ: contact and external forces in -> mask, BEM targets, springs
        organ.clear_forces()
        if f_pts.size:
            organ.apply_forces(f_org, particles=f_pts)
        if self._external is not None:
            organ.apply_forces(self._external[1], particles=self._external[0])
        organ.step(dt)
        #    contact particles sit on the instruments; their neighbours lag with the viscosity
        if f_pts.size:
            _place_particles(organ, f_pts, organ.particle_targets[f_pts])

        # 6. forces on the instruments: sensors, and xfrc_applied for bodies with dofs
        self.instrument_forces[:] = 0.0
        if f_pts.size:
            np.add.at(self.instrument_forces, f_instr, -f_org @ self.rot.T)
        self._apply_to_bodies(model, data, owners, f_pts, f_org, f_owner, K, dt)

    # -----------------------------------------------------------------------------------------

    def _candidates(self, targets, gpos, gmat, moved, grasped):
        """Points that instrument geoms reach along their rest normals.

        Returns ``(points, required inward normal displacement from rest (m), geom slot,
        current normal displacement (m))``, one row per point (the geom reaching deepest).
        """
        pts = self.points
        lo_box = self._rest_lo - 0.5 * (self._rest_hi - self._rest_lo)  # generous: deformation
        hi_box = self._rest_hi + 0.5 * (self._rest_hi - self._rest_lo)
        cand_pts, cand_req, cand_geom, cand_un = [], [], [], []
        self.held_contacts = 0
        for k in range(len(gpos)):
            reach = self._geom_rbound[k] + CONTACT_MARGIN + moved[k]
            if np.any(gpos[k] + reach < lo_box) or np.any(gpos[k] - reach > hi_box):
                self._touching[k] = self._inside_geom[k] = False
                continue
            # broadphase: the point's line (rest point along its rest normal) passes within
            # the geom's bounding sphere
            d = gpos[k] - pts.rest
            along = np.einsum("ij,ij->i", d, pts.normals)
            off2 = np.einsum("ij,ij->i", d, d) - along * along
            near = np.flatnonzero((off2 <= reach * reach) & (along <= reach + CONTACT_MARGIN))
            lo = np.zeros(0)
            if near.size:
                # lines along the rest normals through the rest points (small-deformation
                # contact: the constraint on the normal displacement is then linear)
                lo, hi = line_interval(self._geom_type[k], self._geom_size[k], gpos[k], gmat[k],
                                       pts.rest[near], pts.normals[near])
                # where the point's line meets the geom above its current target: lo and hi
                # measured from the target (a geom entirely below it is inside the organ)
                un = np.einsum("ij,ij->i", targets[near] - pts.rest[near], pts.normals[near])
                # A geom entirely below a point's target is inside the organ there (e.g. the
                # far side of the organ's wall): not a contact - unless the point was in contact
                # at the last step (the rim of an indenter pushes its points below the geom's
                # lower end on their lines: keeping them avoids an in/out cycle).
                # Points whose geom lies more than the margin above them are left out (they
                # cannot be active; an active point has lo = un, so this cannot cycle).
                was = np.isin(near, self._warm)
                hit = np.isfinite(lo) & ((hi >= un) | was) & ((lo - un < CONTACT_MARGIN) | was)
                near, lo, un = near[hit], lo[hit], un[hit]
                held = self.C.held[near]
                self.held_contacts += int(np.count_nonzero(held & (lo < 0)))
                keep = ~held & ~grasped[near]
                near, lo, un = near[keep], lo[keep], un[keep]
            depth = float(np.max(un - lo)) if lo.size else 0.0
            touching = depth > 0.0
            # an instrument found deep inside without having moved there started inside
            if touching and not self._touching[k] and depth > moved[k] + ONSET_TOLERANCE:
                self._inside_geom[k] = True
            if not touching:
                self._inside_geom[k] = False
            self._touching[k] = touching
            if self._inside_geom[k] or near.size == 0:
                continue
            cand_pts.append(near)
            cand_req.append(-lo)
            cand_geom.append(np.full(len(near), k))
            cand_un.append(un)
        self.inside[:] = False
        self.inside[self._geom_instrument[self._inside_geom]] = True
        if not cand_pts:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0)
        cand, req = np.concatenate(cand_pts), np.concatenate(cand_req)
        cgeom, un = np.concatenate(cand_geom), np.concatenate(cand_un)
        order = np.lexsort((-req, cand))
        cand, req, cgeom, un = cand[order], req[order], cgeom[order], un[order]
        first = np.r_[True, cand[1:] != cand[:-1]]
        return cand[first], req[first], cgeom[first], un[first]

    def _grasped(self):
        if not self.grasps:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
        return (np.concatenate([g.points for g in self.grasps]),
                np.concatenate([g.bodies for g in self.grasps]),
                np.concatenate([g.local for g in self.grasps]))

    def _update_grasps(self, data, targets, cand, req, cgeom, un):
        if not self.grasp_enabled:
            return
        kept = []
        for g in self.grasps:
            jaws = self.instruments[g.instrument].jaws
            opening = float(np.linalg.norm(data.xpos[jaws[0]] - data.xpos[jaws[1]]))
            if opening <= g.opening + GRASP_RELEASE_OPENING:
                kept.append(g)
        self.grasps = kept
        holding = {g.instrument for g in self.grasps}
        body = self._geom_body[cgeom]
        for k, ins in enumerate(self.instruments):
            if ins.jaws is None or k in holding:
                continue
            squeezed = (self._geom_instrument[cgeom] == k) & (req + un > 0)
            touched = set(body[squeezed].tolist())
            if not (ins.jaws[0] in touched and ins.jaws[1] in touched):
                continue
            sel = np.flatnonzero(squeezed & np.isin(body, ins.jaws))
            p, b = cand[sel], body[sel]
            # held where the jaw is now: the point's target moved onto the jaw along its normal
            world = self.to_world(targets[p] - (req[sel] + un[sel])[:, None] * self.points.normals[p])
            R = data.xmat[b].reshape(-1, 3, 3)
            local = np.einsum("gji,gj->gi", R, world - data.xpos[b])
            opening = float(np.linalg.norm(data.xpos[ins.jaws[0]] - data.xpos[ins.jaws[1]]))
            self.grasps.append(_Grasp(k, p.astype(np.int64), b.astype(np.int64), local, opening))

    def release(self, instrument=None) -> None:
        """Let go of what a grasper holds (all graspers by default)."""
        self.grasps = [g for g in self.grasps if instrument is not None and
                       self.instruments[g.instrument].name != instrument and g.instrument != instrument]

    def _external_displacement(self, ids) -> np.ndarray:
        """Displacement (m, organ frame) of points ``ids`` due to the external loads."""
        if self._external is None:
            return np.zeros((len(ids), 3))
        ep, ef = self._external
        return (self.C.block(ids, ep) @ ef.ravel()).reshape(-1, 3)

    def _apply_to_bodies(self, model, data, owners, f_pts, f_org, f_owner, K, dt):
        """Linearly implicit contact forces on instrument bodies with dofs (``xfrc_applied``)."""
        import mujoco

        # remove last step's contribution (users may set their own xfrc_applied too)
        prev = dict(zip(self._applied_bodies.tolist(), self._applied[:, :3]))
        if self._applied_bodies.size:
            np.subtract.at(data.xfrc_applied, self._applied_bodies, self._applied)
        self._applied_bodies, self._applied = np.zeros(0, np.int64), np.zeros((0, 6))
        if not f_pts.size:
            return
        dyn = np.flatnonzero([self._body_has_dofs.get(int(b), False) for b in owners])
        if not dyn.size:
            return
        B = len(owners)
        F = np.zeros((B, 3))
        np.add.at(F, f_owner, -f_org)
        # application point: force-weighted centroid of each owner's contact points
        w = np.linalg.norm(f_org, axis=1)
        P = np.zeros((B, 3))
        wsum = np.zeros(B)
        np.add.at(P, f_owner, w[:, None] * self.organ.particle_targets[f_pts])
        np.add.at(wsum, f_owner, w)
        P = self.to_world(P / np.maximum(wsum, 1e-300)[:, None])
        F = F @ self.rot.T
        R = self.rot
        nv = model.nv
        J = np.zeros((3 * len(dyn), nv))
        jac = np.zeros((3, nv))
        for r, i in enumerate(dyn):
            mujoco.mj_jac(model, data, jac, None, P[i], int(owners[i]))
            J[3 * r : 3 * r + 3] = jac
        MinvJ = np.zeros_like(J)
        mujoco.mj_solveM(model, data, MinvJ, J)           # rows of J M^-1 (M symmetric)
        A = J @ MinvJ.T
        v = J @ data.qvel
        bodies = owners[dyn]
        # other forces' acceleration of the points, from the last step: its acceleration less
        # the part our own applied force gave (at rest this is -A F: F_applied = F exactly)
        f_prev = np.concatenate([prev.get(int(b), np.zeros(3)) for b in bodies])
        a_other = J @ data.qacc - A @ f_prev
        dofs = (3 * dyn[:, None] + np.arange(3)).ravel()
        Kd = K[np.ix_(dofs, dofs)].reshape(len(dyn), 3, len(dyn), 3)
        Kw = np.einsum("ij,ajbk,lk->aibl", R, Kd, R).reshape(3 * len(dyn), 3 * len(dyn))
        Fd = implicit_forces(F[dyn].ravel(), Kw, A, v, dt, a_other).reshape(-1, 3)
        torque = np.cross(P[dyn] - data.xipos[bodies], Fd)
        self._applied = np.c_[Fd, torque]
        self._applied_bodies = bodies
        np.add.at(data.xfrc_applied, bodies, self._applied)


def _solve_rows(model, data, J):
    """``M^-1 J^T`` rows: returns ``(J M^-1)`` as (r, nv) using the factorized mass matrix."""
    import mujoco

    out = np.zeros_like(J)
    mujoco.mj_solveM(model, data, out, J)
    return out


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
