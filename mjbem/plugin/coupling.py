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
MuJoCo only the result. One idea per module:

- :mod:`~mjbem.plugin.points`: the contact points, the coarse vertices, edge midpoints and face
  centroids (about 6 per vertex, so that a 4 mm jaw on a 7 mm mesh still finds points), each
  with its coarse face corners and barycentric weights;
- :mod:`~mjbem.plugin.geometry` and :mod:`~mjbem.plugin.detection`: the direction each touched
  point is pushed in (frozen while it stays in contact: no tunnelling) and how far along it the
  instrument asks it to go (small-deformation contact, capped at
  :data:`~mjbem.plugin.detection.MAX_INDENTATION`); one compiled call per step;
- :mod:`~mjbem.plugin.compliance` and :mod:`~mjbem.plugin.solver`: displacements are linear in the
  forces through the organ's own operator ``C = B Xi M B^T``, so the touched points solve a small
  complementarity problem ``A z >= rhs, z >= 0`` by an active set;
- :mod:`~mjbem.plugin.patch` (``contact="patch"``, the default; ``"mask"`` is the paper's
  pressure mask, for reproducing its figures): the unmasked coarse operator plus the half-space
  correction of each point's real contact patch (Hertz for curved tools, a punch for flat
  ones), iterated within the step because a curved tool's patch grows with its force
  (:meth:`OrganCoupling._solve_patch`);
- :mod:`~mjbem.plugin.grasp`: tissue squeezed by both jaws of a grasper is held in the grasper's
  frame (bilateral rows of the same solve) until the jaws open; the jaws stop where they took it;
- :mod:`~mjbem.plugin.wrenches`: instruments with degrees of freedom get the force through
  ``xfrc_applied`` in linearly implicit form (stable for any stiffness and step);
- the organ (:class:`~mjbem.plugin.interface.CoupledOrgan`, :class:`mjbem.organ.Organ`) turns the
  loads into targets and the spring layer follows them; the contact particles are placed on the
  instruments.

The forces are the BEM's own answer for the indentation, with no contact softness in series: a
mocap instrument pressed to a depth feels the BEM force at any timestep and modulus, and nothing
oscillates (nothing feeds back through the spring layer).

Limits: the contact is small-deformation (lines from the rest points, indentations up to
:data:`~mjbem.plugin.detection.MAX_INDENTATION`: an instrument asking for more is reported in
:attr:`OrganCoupling.overdriven`, with a warning); a thin instrument pushed many radii deep can
slip off a point's line (tissue then closes over it, as a puncture). Instruments touching the
organ from inside it (started inside, teleported in) are reported in :attr:`OrganCoupling.inside`
and exert no force until they are out.

Cost: the per-step path is a handful of compiled calls (``detect``, ``assemble``,
``capacitance``, ``contacts``, ``loads``; the organ's ``set_load`` and compiled target update)
with no per-step NumPy bookkeeping on small arrays; the capacitance matrix is reused while the
constraint set (points and directions) is unchanged (a held press). ``python -m mjbem.bench
plugin`` measures it (the paper's Table 2 rows are :attr:`OrganCoupling.timings`).
"""

from __future__ import annotations

import time
import warnings
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from mjbem.plugin import patch, patch_kernels, solve_kernels
from mjbem.plugin.compliance import MaskedCompliance
from mjbem.plugin.detection import (
    CONTACT_MARGIN,
    MAX_INDENTATION,
    ONSET_TOLERANCE,
    ContactDetector,
    Contacts,
)
from mjbem.plugin.geometry import SUPPORTED_GEOMS, check_contact_geom, line_interval, outward_normal
from mjbem.plugin.grasp import Grasping
from mjbem.plugin.instruments import Instrument
from mjbem.plugin.interface import CoupledOrgan
from mjbem.plugin.points import ContactPoints, surface_patches
from mjbem.plugin.solver import ContactSolution, solve_contacts
from mjbem.plugin.wrenches import BodyWrenches, implicit_forces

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
    "OverdriveWarning",
    "CONTACT_MARGIN",
    "ONSET_TOLERANCE",
    "MAX_INDENTATION",
    "SUPPORTED_GEOMS",
]

_EMPTY_INT = np.zeros(0, np.int64)
_EMPTY_3 = np.zeros((0, 3))


#: The contact models (:class:`OrganCoupling`'s ``contact``): the paper's pressure mask, or the
#: instrument's own patch (:mod:`mjbem.plugin.patch`).
CONTACTS = ("mask", "patch")


def _check_contact(contact, organ) -> str:
    if contact is None:
        return "mask" if organ.mask is not None else "patch"
    if contact not in CONTACTS:
        raise ValueError(f"contact must be one of {CONTACTS}, got {contact!r}")
    if contact == "patch" and organ.mask is not None:
        raise ValueError("contact='patch' replaces the pressure mask: build the organ without one "
                         "(mask_scale=None)")
    return contact


def _joined_loads(external, particles, forces):
    """``(particles, forces)`` added to the external loads ``external`` (or None)."""
    if external is None:
        return particles, forces
    return np.concatenate([external[0], particles]), np.concatenate([external[1], forces])


class OverdriveWarning(UserWarning):
    """An instrument asked the organ for more than the contact's small-deformation range."""


class _Grasped(NamedTuple):
    """This step's grasped points, the bodies holding them, their targets (organ frame) and
    instruments."""

    points: np.ndarray
    bodies: np.ndarray
    targets: np.ndarray
    instruments: np.ndarray


_NOTHING_GRASPED = _Grasped(_EMPTY_INT, _EMPTY_INT, _EMPTY_3, _EMPTY_INT)


class _Loads(NamedTuple):
    """What the contact solve hands on: forces on the organ per loaded point (organ frame) and
    their owners, the nodal load on coarse vertices, the force on each instrument (organ frame),
    and the owners' stiffness for the implicit wrenches."""

    points: np.ndarray
    forces: np.ndarray
    owner: np.ndarray
    owners: np.ndarray
    vertices: np.ndarray
    nodal: np.ndarray
    instrument: np.ndarray
    stiffness: np.ndarray
    dynamic: bool


class _Laps:
    """Seconds between successive :meth:`lap` calls, by name."""

    def __init__(self):
        self.seconds = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        t = time.perf_counter()
        self.seconds[name] = t - self._t
        self._t = t


class OrganCoupling:
    """Instrument contacts with one organ inside a MuJoCo model.

    The organ lives in its own frame (its model's coordinates, where its compliance was
    computed); ``pos`` and ``rot`` place it in the world. Contacts are solved in the organ frame;
    forces and positions handed to MuJoCo are in the world frame.

    Parameters
    ----------
    organ : CoupledOrgan
        :class:`mjbem.organ.Organ`, or anything with the names of
        :class:`mjbem.plugin.interface.CoupledOrgan`.
    model : mujoco.MjModel
    instruments : list of Instrument
    pos : (3,) float
        Organ frame origin in the world (m).
    rot : (3, 3) float
        World-from-organ rotation.
    grasp : bool
        Whether graspers grasp (points squeezed by both jaws follow them).
    contact : {"patch", "mask"} or None
        The contact compliance: ``"patch"`` the unmasked operator plus the instruments' own
        contact patches (:mod:`mjbem.plugin.patch`; the organ must have no mask), the physical
        contact; ``"mask"`` the organ's own operator with the paper's pressure mask (for
        reproducing the paper). None (default): ``"mask"`` for an organ built with a mask,
        else ``"patch"``.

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
    overdriven : (i,) bool
        Instruments that asked for more than :data:`MAX_INDENTATION` at the last step: their
        force is that of the capped indentation (an :class:`OverdriveWarning` is issued when an
        instrument becomes overdriven).
    held_contacts : int
        Points on the held region inside an instrument at the last step (reported; they
        cannot move and take no force).
    grasps : list of mjbem.plugin.grasp.Grasp
        The grasps held now.
    timings : dict of str -> float
        Seconds the last :meth:`step` spent per part (the paper's Table 2 rows): ``contact
        detection``, ``capacitance solve``, ``BEM product``, ``springs``, ``forces to MuJoCo``.
    stats : dict
        The last step's ``candidates``, ``active`` points, ``grasped`` points, active-set
        ``iterations`` and whether the capacitance matrix was reused (``matrix_reused``).
    """

    def __init__(self, organ: CoupledOrgan, model, instruments, *, pos=(0.0, 0.0, 0.0), rot=None,
                 grasp: bool = True, contact: str | None = None):
        self.organ = organ
        self.instruments = list(instruments)
        self.pos = np.asarray(pos, dtype=float).reshape(3)
        self.rot = np.eye(3) if rot is None else np.asarray(rot, dtype=float).reshape(3, 3)
        surfaces = organ.surfaces
        cv = np.asarray(surfaces.coarse.vertices, dtype=float)
        cf = np.asarray(surfaces.coarse.faces, dtype=np.int64)
        n = len(cv)
        rest = np.asarray(organ.rest_positions)
        # Contact points: the coarse vertices, edge midpoints and face centroids when the first
        # particles are the coarse vertices (mjbem.surfaces.build's convention), else the
        # particles; the broadphase runs on the coarse targets, or on the particles.
        self._refined = len(rest) >= n and np.allclose(rest[:n], cv, rtol=0, atol=1e-12)
        self._n_coarse = n
        if self._refined:
            self.points = ContactPoints.refined(cv, cf)
            w = self.points.weights > 0
            rows = self.points.corners[w]
            cols = np.broadcast_to(np.arange(len(self.points))[:, None], w.shape)[w]
            inc = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, len(self.points)))
            incidence = (inc.indptr, inc.indices.astype(np.int64))
            self._target_corners = np.ascontiguousarray(self.points.corners)
            self._target_weights = np.ascontiguousarray(self.points.weights)
        else:
            self.points = ContactPoints.from_mesh(cv, cf, surfaces.particles.face,
                                                  surfaces.particles.barycentric)
            p = len(self.points)
            incidence = (np.arange(p + 1, dtype=np.int64), np.arange(p, dtype=np.int64))
            self._target_corners = np.repeat(np.arange(p)[:, None], 3, axis=1)
            self._target_weights = np.tile([1.0, 0.0, 0.0], (p, 1))
        edge_max = float(np.max(np.linalg.norm(cv[cf] - cv[np.roll(cf, 1, axis=1)], axis=2)))
        fine = getattr(surfaces, "fine", None)
        #: (p, 3): the organ's surface normal at each contact point (its fine surface's)
        self._surface_normals = self.points.normals
        if fine is not None:  # the contact on the organ's true surface (ContactPoints.onto)
            self.points, self._surface_normals = self.points.onto(fine.vertices, fine.faces,
                                                                  0.25 * edge_max)
        self.contact = _check_contact(contact, organ)
        self.C = self._contact_compliance()
        if self._patch is not None:   # where a curved tool's patch is centred (_seat_apexes)
            surface = fine if fine is not None else surfaces.coarse
            self._surface_near = surface_patches(self.points.rest, surface.vertices, surface.faces,
                                                 patch_kernels.SEAT_REACH * self._patch.edge)

        import mujoco

        for ins in self.instruments:
            for g in ins.geoms:
                check_contact_geom(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
                                   or f"#{int(g)}", int(model.geom_type[g]), ins.name)
        self._geoms = np.asarray([g for ins in self.instruments for g in ins.geoms], dtype=np.int64)
        self._geom_instrument = np.asarray(
            [k for k, ins in enumerate(self.instruments) for _ in ins.geoms], dtype=np.int64)
        self._geom_body = np.asarray(model.geom_bodyid[self._geoms], dtype=np.int64)
        self._names = [ins.name for ins in self.instruments]
        # contact="patch": the geoms' types and sizes behind their patch laws
        # (mjbem.plugin.patch.contact_laws), and the patches: the curved geoms of one body share
        # one (a probe's tip and the shaft above it press one connected patch)
        self._geom_kind = np.asarray(model.geom_type[self._geoms], dtype=np.int64)
        self._geom_size = np.asarray(model.geom_size[self._geoms], dtype=float).reshape(-1, 3)
        self._body_slot = np.unique(self._geom_body, return_inverse=True)[1].astype(np.int64)
        # the laws that do not depend on the push, once; boxes and cylinders per contact
        self._static_law = patch.static_laws(self._geom_kind, self._geom_size)
        self._pushed_law = np.isin(self._geom_kind, patch.ORIENTED)

        self.detector = ContactDetector(
            model, self._geoms, self._geom_body, self.pos, self.rot, self.points, incidence,
            (self._target_corners, self._target_weights), self.C.held,
            cv if self._refined else rest, (cv, cf), edge_max)
        #: (p, 3) m: each contact point's rest less the blend of its corners' rest targets
        self._point_offset = self.detector.point_offset
        self.grasping = Grasping(self.instruments, self._geoms, self._geom_instrument,
                                 self._geom_body, grasp)
        self.wrenches = BodyWrenches(model, self.pos, self.rot)
        self.timings = {}
        self.reset()

    # -----------------------------------------------------------------------------------------
    # state
    # -----------------------------------------------------------------------------------------

    def reset(self, model=None) -> None:
        """Forget contacts, grasps, external loads and reports (the organ resets itself); with
        ``model``, restore the jaw ranges that grasps narrowed."""
        self.grasping.release_all(model)
        self.detector.reset()
        self.wrenches.reset()
        k = len(self.instruments)
        self.inside = np.zeros(k, bool)
        self.overdriven = np.zeros(k, bool)
        self._overdriven_any = False
        self.instrument_forces = np.zeros((k, 3))
        self.solution = None
        self.held_contacts = 0
        self._external = None
        self._A_key = None                                  # (points, e) behind the cached A
        self._A = None
        self._patch_radius = np.zeros(len(self.points))     # contact="patch": a per point, m
        self._patch_points = _EMPTY_INT                     # ... those with one
        self._patch_pairs = None                            # ... and its pairs behind the cached A
        self._patch_pairs_at = None                         # ... and the rows' positions behind them
        self._apex_points = np.full(len(self._geoms), -1, dtype=np.int64)  # ... apex point per body slot
        self._grasp_masks = None                            # (gp, ginstr, geom mask, point mask)
        self.stats = {"candidates": 0, "active": 0, "grasped": 0, "iterations": 0,
                      "matrix_reused": False}

    @property
    def grasps(self):
        """The grasps held now (:class:`mjbem.plugin.grasp.Grasp`)."""
        return self.grasping.grasps

    @property
    def grasp_enabled(self) -> bool:
        return self.grasping.enabled

    @property
    def external_forces(self):
        """The loads set by :meth:`set_external_forces`: ``(particles (k,) int, forces (k, 3)
        N, organ frame)``, or None."""
        return self._external

    def set_external_forces(self, particles=None, forces=None) -> None:
        """Loads on the organ other than the instruments': forces (N, world frame) at particles,
        e.g. MuJoCo contacts of other bodies with the collision surface. Held until replaced;
        ``None`` clears them."""
        if particles is None or len(particles) == 0:
            self._external = None
            return
        f = np.asarray(forces, dtype=float).reshape(-1, 3) @ self.rot   # world -> organ frame
        self._external = (np.asarray(particles, dtype=np.int64), f)

    def point_targets(self, idx=None) -> np.ndarray:
        """Current elastic target positions of contact points (organ frame, m): their rest
        positions (on the organ's true surface) moved with the blend of their corners'
        targets."""
        idx = slice(None) if idx is None else idx
        t = self.organ.particle_targets
        w, c = self._target_weights[idx], self._target_corners[idx]
        return np.einsum("pk,pkj->pj", w, t[c]) + self._point_offset[idx]

    def point_positions(self, idx=None) -> np.ndarray:
        """Current positions of contact points on the organ's particle surface (organ frame, m)."""
        x = self.organ.particle_positions
        if not self._refined:
            return x if idx is None else x[idx]
        pts = self.points
        idx = np.arange(len(pts)) if idx is None else idx
        return np.einsum("pk,pkj->pj", pts.weights[idx], x[: self._n_coarse][pts.corners[idx]])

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
        """One coupling step at the current MuJoCo pose: call it between ``mj_step1`` and
        ``mj_step2`` (or before ``mj_step`` for RK4 models, see :mod:`mjbem.plugin.scene`).

        The data flow of one MuJoCo step, top to bottom: the instrument geoms' contacts with the
        organ's current shape, the grasps they make or end, the contact solve on the organ's
        compliance, its loads handed to the organ, the organ's step (BEM targets, springs), the
        contact particles placed on the instruments, and the forces on the instruments (their
        sensors' values, ``xfrc_applied`` of bodies with dofs). :attr:`timings` holds the
        seconds of each part (the paper's Table 2 rows).
        """
        laps = _Laps()
        self._follow_material()
        contacts = self._detect_contacts(data)
        laps.lap("detection")
        if self._untouched(contacts):
            self._unload_organ(data)
            laps.lap("untouched")
            self.organ.step(dt)
            laps.lap("organ")
        else:
            contacts, grasped = self._update_grasps(model, data, contacts)
            # a grasp letting go: the load it carried, fading, is a known load this step
            # (mjbem.plugin.grasp: the release), its reaction on the grasper
            fading, user = self.grasping.fading(), self._external
            if fading is not None:
                self._external = _joined_loads(user, fading[0], fading[1])
            try:
                loads = self._solve_contacts(data, contacts, grasped)
                laps.lap("solve")
                self._load_organ(loads)
            finally:
                self._external = user
            if fading is not None:
                np.subtract.at(loads.instrument, fading[2], fading[1])
            laps.lap("load")
            self.organ.step(dt)
            laps.lap("organ")
            self._place_contact_particles(loads)
            laps.lap("placing")
            self._forces_to_instruments(model, data, loads, dt)
            laps.lap("forces")
        self._record(laps.seconds)

    # the parts of a step, in order ------------------------------------------------------------

    def _follow_material(self) -> None:
        """A new material (its modulus scales the operator): rebuild the contact compliance."""
        if self.C.young_modulus != self.organ.material.young_modulus:
            self.C = self._contact_compliance()
            self._A_key = None

    def _detect_contacts(self, data) -> Contacts:
        """The points the instrument geoms reach, with the direction each is pushed in and how
        far (:class:`~mjbem.plugin.detection.ContactDetector`); the reports (:attr:`inside`,
        :attr:`overdriven`, :attr:`held_contacts`) follow."""
        organ = self.organ
        targets = organ.particle_targets
        if self._refined:
            targets = targets[: self._n_coarse]
        det = self.detector
        contacts = det.detect(data, targets, organ.targets_revision)
        self.held_contacts = det.held_contacts
        if det.inside_geom.any() or self.inside.any():
            self.inside[:] = False
            self.inside[self._geom_instrument[det.inside_geom]] = True
        if det.deepest > 0.0 or self._overdriven_any:
            self._report_overdriven(det.overdriven_geom)
        return contacts

    def _untouched(self, contacts: Contacts) -> bool:
        """Nothing touched, held or loaded: an untouched organ costs (almost) nothing."""
        return (not contacts.points.size and not self.grasping.active
                and not self.detector.in_contact.size and self._external is None)

    def _unload_organ(self, data) -> None:
        """The last contact ended: no load on the organ, no force on the instruments."""
        if self.solution is None or self.solution.points.size:
            self.organ.clear_forces()
            self.solution = ContactSolution(_EMPTY_INT, _EMPTY_3, _EMPTY_INT, np.zeros((0, 0)), 0)
            self.instrument_forces[:] = 0.0
            self.stats.update(candidates=0, active=0, grasped=0, iterations=0)
            self.wrenches.remove(data)

    def _update_grasps(self, model, data, contacts: Contacts):
        """Grasps: capture tissue both jaws press, release when the jaws open
        (:class:`~mjbem.plugin.grasp.Grasping`). The grasped vertices follow the grasper
        rigidly; the grasping instrument's own contacts are left to the grasp."""
        g = self.grasping
        if g.concerned(contacts.geom):
            g.update(model, data, contacts, self.detector.in_contact, self._held_vertices,
                     lambda verts: self.to_world(self.point_targets(verts)), self.solution)
        if not g.grasps:
            return contacts, _NOTHING_GRASPED
        gp, gbody, glocal, ginstr = g.held()
        free_geom, free_point = self._not_grasped(gp, ginstr)
        keep = free_geom[contacts.geom] & free_point[contacts.points]
        gtarget = self.to_organ(data.xpos[gbody] + np.einsum(
            "gij,gj->gi", data.xmat[gbody].reshape(-1, 3, 3), glocal))
        return contacts.select(keep), _Grasped(gp, gbody, gtarget, ginstr)

    def _solve_contacts(self, data, contacts: Contacts, grasped: _Grasped) -> _Loads:
        """The capacitance solve on the touched points: each point's displacement from rest
        along ``e = -m`` must reach the geom's surface on its line (less what the external loads
        give), a grasped point's displacement is the jaw's; then the forces on the organ per
        point, split onto the points' coarse face corners."""
        cand, req, cgeom, un, mdir = contacts
        gp, gbody, gtarget, ginstr = grasped
        pts = self.points
        if self._external is None:
            u_c = np.zeros((len(cand), 3))
            u_g = np.zeros((len(gp), 3)) if gp.size else u_c
        else:
            u_c, u_g = self._external_displacement(cand), self._external_displacement(gp)
        frozen = mdir                        # the detector keeps the points' own lines
        apexes = apex_rows = None
        if self._patch is not None and len(cand):
            req, mdir, apexes, apex_rows = self._seat_apexes(cand, req, cgeom, mdir)
        point, e, rhs, uni, owners, G, dynamic, warm = solve_kernels.assemble(
            cand, req, cgeom, mdir, u_c, gp, gbody, gtarget, u_g, pts.rest, self._geom_body,
            self.wrenches.body_dofs, self.detector.direction_geom, self._broadphase_targets(),
            self._target_corners, self._target_weights, data.xipos, self.pos, self.rot)
        iters = 0
        K = np.zeros((6 * len(owners), 6 * len(owners)))
        if len(rhs):
            if self._patch is None:
                A = self._constraint_matrix(point, e)
                z, Kd, iters, active = solve_contacts(A, rhs, uni, G if dynamic else None, warm=warm)
            else:
                z, Kd, iters, active = self._solve_patch(point, e, rhs, uni, G if dynamic else None,
                                                         warm, cgeom, apexes, apex_rows)
            if dynamic:
                K = Kd
            ac = active[: len(cand)]
            # directions stay fixed while a point is in contact or near the tool
            self.detector.keep_in_contact(cand[ac], cgeom[ac], frozen[ac], cand)
            f_pts, f_org, f_owner, nodes, nodal, instrument = solve_kernels.loads(
                cand, cgeom, mdir, gp, gbody, ginstr, z, self._geom_body, self._geom_instrument,
                owners, self._target_corners if not self._refined else pts.corners, pts.weights,
                len(self.instruments))
        else:
            self.detector.keep_in_contact(_EMPTY_INT, _EMPTY_INT, _EMPTY_3)
            f_pts, f_org, f_owner = _EMPTY_INT, _EMPTY_3, _EMPTY_INT
            nodes, nodal = _EMPTY_INT, _EMPTY_3
            instrument = np.zeros((len(self.instruments), 3))
        self.stats.update(candidates=int(cand.size), active=int(self.detector.in_contact.size),
                          grasped=int(gp.size), iterations=int(iters))
        self.solution = ContactSolution(points=f_pts, forces=f_org, owner=f_owner, stiffness=K,
                                        iterations=iters)
        return _Loads(f_pts, f_org, f_owner, owners, nodes, nodal, instrument, K, dynamic)

    def _load_organ(self, loads: _Loads) -> None:
        """Contact and external forces on the organ (its step turns them into targets)."""
        organ = self.organ
        if self._refined:
            organ.set_load(loads.vertices, loads.nodal)     # distinct, sorted coarse vertices
        else:
            organ.clear_forces()
            if loads.points.size:
                organ.apply_forces(loads.forces, particles=loads.points)
        if self._external is not None:
            organ.apply_forces(self._external[1], particles=self._external[0])

    def _place_contact_particles(self, loads: _Loads) -> None:
        """Contact particles sit on the instruments; their neighbours lag with the viscosity."""
        f_pts = loads.points
        placed = f_pts[f_pts < self._n_coarse] if self._refined else f_pts
        if placed.size:
            self.organ.place_particles(placed, self.organ.particle_targets[placed])

    def _forces_to_instruments(self, model, data, loads: _Loads, dt) -> None:
        """Forces on the instruments: their sensors' values (:attr:`instrument_forces`, world)
        and ``xfrc_applied`` for bodies with dofs (linearly implicit)."""
        np.matmul(loads.instrument, self.rot.T, out=self.instrument_forces)
        if loads.dynamic and loads.points.size:
            self.wrenches.apply(model, data, loads.owners, loads.points, loads.forces, loads.owner,
                                loads.stiffness, dt, self.point_targets)
        else:
            self.wrenches.remove(data)

    # helpers ------------------------------------------------------------------------------------

    def _record(self, s) -> None:
        """:attr:`timings` of the last step (s): the load handed to the organ and its target
        update are the BEM product; its spring update and the contact particles placed on
        the instruments are the springs."""
        targets = self.organ.step_timings.get("targets", 0.0)
        self.timings = {"contact detection": s["detection"], "capacitance solve": s.get("solve", 0.0),
                        "BEM product": s.get("load", 0.0) + targets,
                        "springs": max(s["organ"] - targets, 0.0) + s.get("placing", 0.0),
                        "forces to MuJoCo": s.get("forces", 0.0)}

    def _report_overdriven(self, geoms) -> None:
        """:attr:`overdriven` per instrument; a warning when one becomes overdriven."""
        now = np.zeros(len(self.instruments), bool)
        now[self._geom_instrument[geoms]] = True
        for k in np.flatnonzero(now & ~self.overdriven):
            warnings.warn(
                f"instrument {self._names[k]!r} asks the organ for a "
                f"{self.detector.deepest * 1e3:.0f} mm indentation, past the contact's "
                f"small-deformation range ({MAX_INDENTATION * 1e3:.0f} mm): its force is that of "
                f"a {MAX_INDENTATION * 1e3:.0f} mm indentation while it stays overdriven "
                "(OrganCoupling.overdriven)", OverdriveWarning, stacklevel=4)
        self.overdriven[:] = now
        self._overdriven_any = bool(now.any())

    def _broadphase_targets(self) -> np.ndarray:
        """(n, 3) targets of the coarse vertices (refined points), or of the particles."""
        t = self.organ.particle_targets
        return t[: self._n_coarse] if self._refined else t

    def _not_grasped(self, gp, ginstr):
        """Masks over geom slots (of instruments not grasping) and contact points (not
        grasped), for the grasped arrays ``gp``, ``ginstr`` (:meth:`Grasping.held`: the same
        arrays while the grasps last, so the masks are built once per capture or release)."""
        cached = self._grasp_masks
        if cached is not None and cached[0] is gp and cached[1] is ginstr:
            return cached[2], cached[3]
        grasping = np.zeros(len(self.instruments), bool)
        grasping[ginstr] = True
        free_point = np.ones(len(self.points), bool)
        free_point[gp] = False
        free_geom = ~grasping[self._geom_instrument]
        self._grasp_masks = (gp, ginstr, free_geom, free_point)
        return free_geom, free_point

    def _held_vertices(self, points) -> np.ndarray:
        """The free points a grasp holds for loaded points: the coarse vertices of their faces
        (refined points), or the points themselves."""
        if not self._refined:
            return np.unique(points)
        pts = self.points
        verts = np.unique(pts.corners[points][pts.weights[points] > 0])
        return verts[~self.C.held[verts]]

    def _constraint_matrix(self, points, e) -> np.ndarray:
        """:meth:`MaskedCompliance.constraint_matrix`, reused while the constraint set (points
        and directions, bit for bit) is the one behind the last matrix (a held press)."""
        key = self._A_key
        if (key is not None and key[0].shape == points.shape and np.array_equal(key[0], points)
                and np.array_equal(key[1], e)):
            self.stats["matrix_reused"] = True
            return self._A
        self._A = self.C.constraint_matrix(points, e, checked=False)
        self._A_key = (points, e)
        self.stats["matrix_reused"] = False
        return self._A

    def _contact_compliance(self) -> MaskedCompliance:
        """The contact solve's operator: the organ's own (masked) one, or for
        ``contact="patch"`` the unmasked coarse operator with its sub-element correction
        (:class:`mjbem.plugin.patch.PatchCorrection`, :attr:`_patch`)."""
        organ = self.organ
        if self.contact == "mask":
            self._patch = None
            return MaskedCompliance.of_organ(organ, self.points)
        C = MaskedCompliance(organ.compliance, self.points)
        surfaces = organ.surfaces
        self._patch = patch.PatchCorrection(
            surfaces.coarse.vertices, surfaces.coarse.faces, self.points, C.free_weights,
            organ.material.young_modulus, organ.material.poisson_ratio)
        return C

    def _seat_apexes(self, cand, req, cgeom, mdir):
        """A curved tool's Hertz patch is centred where its core is nearest the organ (its
        apex), not on whichever contact point lies near it: a point carries its share of the
        patch centred on itself, so a sphere whose axis passed 2.6 mm from the nearest point
        felt 0.27 of Hertz's force at 0.5 mm (block, 600 vertices; 0.27-1.22 over sites and
        resolutions; now 0.98-0.99 everywhere, ``tests/test_patch_contact.py``). Per body's
        curved patch (spheres, capsules, ellipsoids), the row of the point nearest its geom's core
        axis (across the organ's surface normal at the point, :attr:`_surface_normals`) is
        moved to the apex: its rest position onto the point of the organ's fine surface nearest
        the core (:attr:`_surface_near`, :func:`~mjbem.plugin.points.surface_patches`), its line
        through the core and its depth along it, capped at ``MAX_INDENTATION``
        (:func:`~mjbem.plugin.geometry.line_interval`; along the point's own frozen line
        instead the block's presses between points were 0.99-1.05 of the law, against
        0.98-0.99); its load stays on its point's face corners, the detector keeps the point's
        own line (:func:`mjbem.plugin.patch_kernels.apexes`). Returns ``req``, ``mdir``
        (copies), the rows' rest positions and the apex row of each body slot (-1: none; both
        None when no body has one)."""
        req, mdir, rest, rows = patch_kernels.apexes(
            cand, req, cgeom, mdir, self.point_targets(cand), self._geom_kind, self._geom_size,
            self.detector.geom_positions(), self.detector.geom_frames(), self._body_slot,
            self.points.rest, self._surface_normals, *self._surface_near,
            self._patch.weights, self._patch.edge, MAX_INDENTATION, self._apex_points)
        self._apex_points[:] = -1
        self._apex_points[: len(rows)] = np.where(rows >= 0, cand[np.maximum(rows, 0)], -1)
        if not (rows >= 0).any():
            return req, mdir, None, None
        apex_of_slot = np.full(len(self._geoms), -1, dtype=np.int64)
        apex_of_slot[: len(rows)] = rows
        return req, mdir, rest, apex_of_slot

    def _solve_patch(self, point, e, rhs, uni, G, warm, cgeom, apexes=None, apex_rows=None):
        """``contact="patch"``: the contact solve on the coarse operator plus the sub-element
        correction of the instruments' patches (:mod:`mjbem.plugin.patch`), iterated within
        the step because a curved tool's patch grows with its force: solve, update the
        patch radius of each geom's points from its patch's force (the body's curved geoms
        together), re-solve, until the forces change by less than
        :data:`~mjbem.plugin.patch.FORCE_RTOL` (at most
        :data:`~mjbem.plugin.patch.MAX_ITERATIONS`), or, when every patch was in contact at the
        last step, until the radii change by less than :data:`~mjbem.plugin.patch.LAG_RTOL`
        (the fixed point then converges over the steps). Grasped (bilateral) rows keep the
        coarse operator. The rows inside a curved patch's Hertz disc (within
        :data:`~mjbem.plugin.patch.COVERED` radii of its apex row, ``apex_rows`` per body slot)
        are its apex's (:func:`~mjbem.plugin.patch.covered_rows`): left out of the solve.
        Returns what :func:`solve_contacts` returns (iterations summed)."""
        A0 = self._constraint_matrix(point, e)
        nc = len(cgeom)
        if nc == 0:                          # only grasped rows: the coarse operator
            self.stats["patch_iterations"] = 0
            self._forget_patches()
            return solve_contacts(A0, rhs, uni, G, warm=warm)
        pts = point[:nc]
        # the pairs are reused while the constraint set and the rows' positions (an apex row's
        # moves with its tool) are those they were prepared for (a held press)
        at = self._patch_pairs_at
        if (not self.stats["matrix_reused"] or self._patch_pairs is None
                or self._patch_pairs.r.shape[0] != nc
                or (apexes is None) != (at is None)
                or (apexes is not None and not np.array_equal(apexes, at))):
            self._patch_pairs = self._patch.prepare(pts, e[:nc], apexes)
            self._patch_pairs_at = apexes
        kind, tool = self._static_law[0][cgeom], self._static_law[1][cgeom]
        oriented = np.flatnonzero(self._pushed_law[cgeom])
        if oriented.size:                    # boxes and cylinders: the face across the push
            g = cgeom[oriented]
            kind[oriented], tool[oriented] = patch.contact_laws(
                self._geom_kind[g], self._geom_size[g], self.detector.geom_frames()[g],
                e[oriented])
        tool = self._patch.effective_tool(kind, tool, pts)   # the organ's curvature
        group = 2 * self._body_slot[cgeom] + kind
        a = self._patch_radius[pts]
        new = ~(a > 0)
        fresh = False                        # a patch with no point in contact at the last step
        if new.any():
            # points joining a patch in contact take its radius; a new patch's, from the depths
            groups = 2 * len(self._geoms)
            held = np.zeros(groups)
            np.maximum.at(held, group, a)
            joining = new & (held[group] > 0)
            a = np.where(joining, held[group], a)
            entering = new & ~joining
            if entering.any():
                fresh = True
                pressed = np.bincount(group, rhs[:nc] > 0, minlength=groups)
                a = np.where(entering, self._patch.initial_radius(kind, tool, rhs[:nc],
                                                                  pressed[group]), a)
            a = np.maximum(a, self._patch.min_radius)
        history = np.zeros((3, 2 * len(self._geoms)))
        owner, reach = patch.covered_rows(apexes, apex_rows, self._body_slot[cgeom], kind)
        free = rhs
        iters = 0
        for k in range(patch.MAX_ITERATIONS):
            A = self._patch.corrected(A0, kind, a, self._patch_pairs)
            if owner is not None:            # covered rows never press (the apex's patch does)
                covered = reach < patch.COVERED * a[np.maximum(owner, 0)]
                free = rhs.copy()
                free[:nc][covered] = -1.0      # m: a displacement no press asks
            z, K, it, active = solve_contacts(A, free, uni, G, warm=warm)
            iters += it
            warm = active
            # the patches' radii from their forces (a curved tool's patch: one Hertz patch,
            # the whole force of the body's curved geoms) and contact counts (a flat one's);
            # a ~ F^(1/3): a relative change of FORCE_RTOL / 3 in a is FORCE_RTOL in F
            a, change = self._patch.next_radii(z[:nc], group, kind, tool, a, history, k)
            if change <= (patch.FORCE_RTOL / 3 if fresh else patch.LAG_RTOL):
                break
        self.stats["patch_iterations"] = k + 1
        self._forget_patches()
        on = pts[z[:nc] > 0]
        self._patch_radius[on] = a[z[:nc] > 0]
        self._patch_points = on
        return z, K, iters, active

    def _forget_patches(self) -> None:
        """No point has a patch radius (the last step's are reset)."""
        self._patch_radius[self._patch_points] = 0.0
        self._patch_points = _EMPTY_INT

    def _external_displacement(self, ids) -> np.ndarray:
        """Displacement (m, organ frame) of contact points ``ids`` due to the external loads:
        the operator read at their face corners only (particles = vertices)."""
        ep, ef = self._external
        pts = self.points
        corners = pts.corners[ids]
        verts, slot = np.unique(corners, return_inverse=True)
        u = self.C.response.displacement_at(verts, ep, ef)
        return np.einsum("pk,pkj->pj", pts.weights[ids], u[slot.reshape(corners.shape)])
