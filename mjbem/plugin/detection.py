"""Contact detection: which contact points the instrument geoms reach, along which line, how deep.

- a point near an instrument geom gets a direction ``m`` towards it: minus the geom's outward
  normal at the point closest to the point's target, at the geom's *last* pose, frozen from the
  point's first contact while it stays in contact or near the geom (one of its candidates: a
  rim point that lets go for a step comes back along the same line, not along a new one that
  asks for another depth); the problem is then linear while a press is held, and a geom that
  crossed the point in one step still pushes it the way it came: no tunnelling at 1 m/s; the
  frozen direction holds for the geoms of that body only: another body (the other jaw of a
  grasper) meets the point as a new point, along its own normal (along the first jaw's line the
  second may lie beyond the point and ask for a push through it);
- along the line ``rest + s m`` the geom occupies ``[lo, hi]``: the point's displacement along
  ``-m`` must reach ``-lo`` (small-deformation contact, linear in the displacements), capped at
  :data:`MAX_INDENTATION`, beyond which the instrument is reported as overdriven;
- a geom that starts touching from inside the organ (started inside, teleported in) is reported
  and exerts no force until it is out;
- a flat geom (box, cylinder) that already touches takes no new point whose target is inside it
  at both poses (its direction would fall back to the rest normal) or that lies beyond its far
  side along its line: a thin jaw meeting the tissue edge-on asked such points for a push of
  4.5 mm through the jaw (:func:`mjbem.plugin.kernels.detect`).

The broadphase looks the coarse targets up in a grid of their rest positions grown by the
largest target displacement (:class:`RestGrid`), and a geom known to be farther from the organ
than it has moved since skips it. All of it is one compiled call per step,
:func:`mjbem.plugin.kernels.detect`; :class:`ContactDetector` holds its state and buffers.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from mjbem.plugin import kernels
from mjbem.plugin.geometry import half_extents

__all__ = ["ToolShapes", "CONTACT_MARGIN", "CLEAR_MARGIN", "ONSET_TOLERANCE", "MAX_INDENTATION",
           "Contacts", "RestGrid", "ContactDetector"]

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
#: The deepest indentation (m) the contact asks of a point: the small-deformation range. The
#: contact is linear elasticity on lines from the rest points; at 2 cm an organ 6-10 cm thick
#: (the liver, the kidney) is strained 20-30 % under the instrument, past which the linear
#: answer is no longer a model of the tissue and grows without bound (a probe moved 10 cm into
#: the liver in one step: 254 N and a crushed surface). A point the instrument would push
#: deeper is pushed this far, and the instrument is reported as overdriven
#: (:attr:`ContactDetector.overdriven_geom`).
MAX_INDENTATION = 0.02

_EMPTY_INT = np.zeros(0, np.int64)


class Contacts(NamedTuple):
    """The candidate points of one step (sorted), each with the geom reaching deepest below it.

    ``required``: displacement from rest along ``-m`` the point needs (m, at most
    :data:`MAX_INDENTATION`); ``geom``: geom slot; ``un``: current displacement along ``m`` (m);
    ``directions``: ``m`` (organ frame, unit).
    """

    points: np.ndarray
    required: np.ndarray
    geom: np.ndarray
    un: np.ndarray
    directions: np.ndarray

    def select(self, keep) -> "Contacts":
        return Contacts(*(a[keep] for a in self))


@dataclasses.dataclass(frozen=True)
class ToolShapes:
    """The geoms that press the organ at one step (organ frame): their types, sizes, bounding
    radii (m), poses, and the way each pushes the tissue (minus the mean direction of its points
    in contact)."""

    kinds: np.ndarray
    sizes: np.ndarray
    bounds: np.ndarray
    pos: np.ndarray
    mat: np.ndarray
    push: np.ndarray

    def push_out(self, vertices) -> np.ndarray:
        """``vertices (n, 3)`` (organ frame, m: the render mesh) with those inside a geom moved
        out of it along its push to its surface: the tissue under a tool takes the tool's shape,
        which the particles (a few millimetres apart) and the kernel interpolation between them
        cannot draw. A vertex just inside moves a little, one deep inside to the tool's surface,
        so the surface stays continuous at the patch's rim. A copy when any moved, else
        ``vertices`` itself."""
        out = vertices
        for g in range(len(self.kinds)):
            e = self.push[g]
            if not e.any():
                continue
            near = np.flatnonzero(np.linalg.norm(out - self.pos[g], axis=1) <= self.bounds[g])
            if not near.size:
                continue
            push = np.tile(e, (len(near), 1))
            lo, hi = np.empty(len(near)), np.empty(len(near))
            kernels.interval(int(self.kinds[g]), self.sizes[g], self.pos[g], self.mat[g],
                             np.ascontiguousarray(out[near]), push, lo, hi)
            inside = (lo <= 0.0) & (hi > 0.0)
            if inside.any():
                if out is vertices:
                    out = np.array(vertices, dtype=float)
                out[near[inside]] += hi[inside, None] * push[inside]
        return out


@dataclasses.dataclass(frozen=True)
class RestGrid:
    """A uniform grid of rest points for the broadphase; cells about twice the longest coarse
    edge (a few points per cell)."""

    rest: np.ndarray        # (n, 3) the points
    lo: np.ndarray          # (3,) lower corner
    h: float                # cell size (m)
    dims: np.ndarray        # (3,) cells per axis
    start: np.ndarray       # (cells + 1,) CSR start of each cell
    verts: np.ndarray       # point ids by cell

    @classmethod
    def build(cls, rest, edge) -> "RestGrid":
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
        return cls(rest, lo, float(h), dims, np.cumsum(start), order)

    def as_tuple(self):
        return (self.rest, self.lo, self.h, self.dims, self.start, self.verts)


class ContactDetector:
    """The per-step contact detection of one organ and its instruments' geoms.

    Parameters
    ----------
    model : mujoco.MjModel
    geoms, geom_body : (g,) int
        The instruments' contact geoms (MuJoCo ids, primitive types) and their bodies.
    pos, rot : (3,), (3, 3) float
        The organ frame in the world.
    points : mjbem.plugin.points.ContactPoints
    incidence : ((n + 1,) int, (k,) int)
        CSR vertex -> contact points (the points on each broadphase vertex's faces).
    target_map : ((p, 3) int, (p, 3) float)
        How each point's target follows from the broadphase array (corners, weights).
    held : (p,) bool
        Points on the held region (no compliance: they take no contact, and are counted).
    grid_points : (n, 3) float
        Rest positions of the broadphase array (coarse vertices, or particles).
    surface : ((v, 3) float, (f, 3) int)
        The coarse rest surface (the winding-number inside test of the onset).
    edge_max : float
        Longest coarse edge (m).

    Attributes
    ----------
    directions : (p, 3) float
        Frozen push directions ``m`` of the points in contact (organ frame).
    direction_geom : (p,) int
        The geom slot each point's direction belongs to (-1: not in contact).
    in_contact : (w,) int
        The points in contact at the last step (they keep their directions).
    inside_geom : (g,) bool
        Geoms reported as having started inside the organ.
    overdriven_geom : (g,) bool
        Geoms that asked for more than :data:`MAX_INDENTATION` at the last step.
    deepest : float
        The deepest indentation (m) they asked for (0.0 when none did).
    held_contacts : int
        Points on the held region inside a geom at the last step.
    """

    def __init__(self, model, geoms, geom_body, pos, rot, points, incidence, target_map, held,
                 grid_points, surface, edge_max):
        geoms = np.asarray(geoms, dtype=np.int64)
        kinds = np.asarray(model.geom_type[geoms], dtype=np.int64)
        sizes = np.asarray(model.geom_size[geoms], dtype=float)
        halves = np.array([half_extents(int(t), sz) for t, sz in zip(kinds, sizes)]).reshape(-1, 3)
        ng, npts = len(geoms), len(points)
        self.n_geoms = ng
        self._geom_table = (geoms, kinds, sizes, halves, np.asarray(geom_body, dtype=np.int64))
        self._frame = (pos, rot)
        self._grid = RestGrid.build(grid_points, edge_max).as_tuple()
        corners, weights = target_map
        chord = np.einsum("pk,pka->pa", weights, np.asarray(grid_points, dtype=float)[corners])
        #: (p, 3) m: each point's rest less the blend of its corners' rest targets (the points
        #: lie on the organ's true surface, :meth:`mjbem.plugin.points.ContactPoints.onto`)
        self.point_offset = np.ascontiguousarray(points.rest - chord)
        self._points = (incidence[0], incidence[1], corners, weights, points.rest, points.normals,
                        np.ascontiguousarray(held), self.point_offset)
        self._surface = (np.ascontiguousarray(surface[0], dtype=float),
                         np.ascontiguousarray(surface[1], dtype=np.int64))
        cap = max(1, ng * npts)
        self._scratch = (np.zeros(npts, np.int64), np.zeros(npts, np.int64),
                         np.zeros(1, np.int64), np.zeros(len(grid_points), np.int64),
                         np.zeros(npts, np.int64), np.zeros(cap, np.int64), np.zeros(cap),
                         np.zeros(cap), np.zeros((cap, 3)), np.zeros(cap, np.int64))
        self._limits = (float(edge_max), CONTACT_MARGIN, ONSET_TOLERANCE, CLEAR_MARGIN,
                        MAX_INDENTATION)
        self._npts = npts
        self._pose = (np.zeros((ng, 3)), np.zeros((ng, 3, 3)))       # this step's (written)
        self._last_pose = (np.zeros((ng, 3)), np.zeros((ng, 3, 3)))  # the last step's
        self._bounds = np.zeros(7)                  # targets' box and max displacement
        self.reset()

    def reset(self) -> None:
        g = self.n_geoms
        self._has_prev = False
        self._bounds_revision = None
        self._clear = np.zeros(g, bool)             # geoms known to be far (see detect)
        self._clear_pose = np.zeros((g, 13))
        self._touching = np.zeros(g, bool)
        self.inside_geom = np.zeros(g, bool)
        self.overdriven_geom = np.zeros(g, bool)
        self.deepest = 0.0          # deepest indentation asked beyond MAX_INDENTATION (0: none)
        self.held_contacts = 0
        self.in_contact = _EMPTY_INT
        self._frozen = _EMPTY_INT           # points with a frozen direction (in contact or near)
        self._mark = np.zeros(self._npts, bool)
        self.directions = np.zeros((self._npts, 3))
        self.direction_geom = np.full(self._npts, -1, np.int64)

    def detect(self, data, targets, revision) -> Contacts:
        """The points the geoms reach at their current pose (``data.geom_xpos`` / ``geom_xmat``).

        Parameters
        ----------
        targets : (n, 3) float
            The broadphase array's current targets (organ frame).
        revision : int
            Changes when ``targets`` do (their box is kept while it does not).
        """
        recompute = revision != self._bounds_revision
        self._bounds_revision = revision
        pose, last = self._pose, self._last_pose
        state = (self.directions, self.direction_geom, self.in_contact, self._touching,
                 self.inside_geom, self.overdriven_geom, self._clear, self._clear_pose)
        cand, req, cgeom, un, m, held, self.deepest = kernels.detect(
            self._geom_table, (data.geom_xpos, data.geom_xmat), self._frame,
            (self._has_prev, last[0], last[1], pose[0], pose[1]),
            (targets, recompute, self._bounds), self._grid, self._points, state, self._surface,
            self._scratch, self._limits)
        # this step's poses are the next step's last poses
        self._pose, self._last_pose = last, pose
        self._has_prev = True
        self.held_contacts = int(held)
        return Contacts(cand, req, cgeom, un, m)

    def geom_positions(self) -> np.ndarray:
        """(g, 3): the geoms' positions at this step (organ frame, m)."""
        return self._last_pose[0]

    def geom_frames(self) -> np.ndarray:
        """(g, 3, 3): the geoms' rotations at this step (organ frame; columns their axes)."""
        return self._last_pose[1]

    def tool_shapes(self) -> "ToolShapes":
        """The geoms pressing the organ this step, for the render mesh (:class:`ToolShapes`, a
        copy: a renderer on another thread may use it while the next steps run)."""
        pts = self.in_contact
        _, kinds, sizes, halves, _ = self._geom_table
        gpos, gmat = self._last_pose              # this step's poses (detect swapped them)
        pressing = np.unique(self.direction_geom[pts]) if pts.size else _EMPTY_INT
        push = np.zeros((len(pressing), 3))
        for k, g in enumerate(pressing):
            m = self.directions[pts[self.direction_geom[pts] == g]].sum(axis=0)
            norm = np.linalg.norm(m)
            push[k] = -m / norm if norm > 0.0 else 0.0
        return ToolShapes(kinds[pressing], sizes[pressing], np.linalg.norm(halves[pressing], axis=1),
                          gpos[pressing].copy(), gmat[pressing].copy(), push)

    def keep_in_contact(self, points, geoms, directions, candidates=_EMPTY_INT) -> None:
        """The points in contact after this step's solve keep their directions (frozen from
        their first contact); so do points that were frozen and let go of the organ but are
        still ``candidates`` of this step (near the geom: a point on the rim of a press that
        drops out for a step and comes back meets the tool along the line it left on, not
        along a new one that asks for a different depth: a one-step jump of the force); the
        others let go of theirs."""
        old = self._frozen
        near = _EMPTY_INT
        if old.size and candidates.size:
            mark = self._mark                     # candidates, less the points in contact
            mark[candidates] = True
            mark[points] = False
            near = old[mark[old]]
            mark[candidates] = False
        kept_geom = self.direction_geom[near]
        self.direction_geom[old] = -1
        self.direction_geom[near] = kept_geom
        self.in_contact = points
        self.direction_geom[points] = geoms
        self.directions[points] = directions
        self._frozen = np.concatenate((points, near)) if near.size else points
