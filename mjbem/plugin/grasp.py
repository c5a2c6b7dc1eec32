"""Grasping: tissue squeezed by both jaws of a grasper follows the grasper until the jaws open.

When both jaws of a grasper press tissue (and its jaw servo is not commanded open), the coarse
vertices under the jaws' loaded points are held rigidly in the grasper's root frame (bilateral
rows of the contact solve), where the contacts left them: with the same other loads that
reproduces the contact forces that put them there (the BEM is linear and the jaws' load lies on
the held vertices), so the capture itself makes no force jump. The jaws stop where they took the
tissue: the joint range is narrowed and, for position servos, so is the control range (a joint
limit alone is soft, and a servo squeezing into it lets the jaw creep past the stop into the
tissue it holds). Commanding the servo open of the stop, or opening the jaws 1 mm, lets go,
and the organ recovers with its viscosity.

The release hands the load back with the jaws' motion, not in one step: the grasp's bilateral
rows end when the release starts, and the force they carried (on each held vertex, from the
last solve) stays on the organ as a known load ``alpha f`` whose share ``alpha`` falls from 1 to
0 as the jaws open (:data:`GRASP_RELEASE_OPENING` of opening, or half the travel the servo is
commanded open, whichever comes first; :data:`GRASP_RELEASE_TIME` at the latest), while the
grasper's own contacts are back in the solve: the tissue settles onto the jaw beneath it as the
grip lets go (a squeeze that opens hands back its friction-held load as the normal force falls).
With the whole load on the held vertices the known load reproduces the held state exactly at
``alpha = 1``, so the force on the grasper is continuous at the start of the release, changes
by at most ``|f| d alpha`` per step, and is continuous at its end (``alpha = 0``).

This is the one place that writes the model: ``model.jnt_range`` and
``model.actuator_ctrlrange`` / ``actuator_ctrllimited`` of the jaws, narrowed at a capture and
restored at the release (or by :meth:`Grasping.release_all`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["Grasp", "Release", "Grasping", "GRASP_RELEASE_OPENING", "GRASP_RELEASE_COMMAND",
           "GRASP_RELEASE_TIME"]

#: A grasp is released when the jaws open this much (m) beyond their distance at capture.
GRASP_RELEASE_OPENING = 1.0e-3
#: ... or when the moving jaw's position servo is commanded this far (m or rad of its joint)
#: open of the stop set at capture: the drive no longer squeezes, the grip is gone.
GRASP_RELEASE_COMMAND = 2.0e-4
#: The release (module docstring) is over this long (s) after it started at the latest, however
#: little the jaws open (a servo commanded barely open of its stop).
GRASP_RELEASE_TIME = 0.2

_EMPTY_INT = np.zeros(0, np.int64)


@dataclasses.dataclass
class Grasp:
    """One grasp: contact points held in the grasper's root frame."""

    instrument: int
    points: np.ndarray        # (g,) contact point ids (coarse vertices)
    body: int                 # the grasper's root body, which holds them
    local: np.ndarray         # (g, 3) positions in that body's frame (m)
    opening: float            # jaw distance at capture (m)
    stops: list = dataclasses.field(default_factory=list)  # (joint, original range) to restore
    # (actuator, original ctrlrange, original ctrllimited, ctrl at the stop, joint per ctrl)
    ctrl_stops: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Release:
    """A grasp letting go (module docstring): the load it carried, handed back to the organ
    as the jaws open."""

    grasp: Grasp              # the grasp released (its stops are restored at the end)
    forces: np.ndarray        # (g, 3) force on the organ at each held vertex (N, organ frame)
    start: float              # data.time when the release started (s)
    share: float = 1.0        # alpha: the share of ``forces`` still on the organ


class Grasping:
    """The grasps of one organ's instruments (the module docstring's state machine).

    Parameters
    ----------
    instruments : list of mjbem.plugin.instruments.Instrument
    geoms, geom_instrument, geom_body : (g,) int
        The instruments' contact geoms (MuJoCo ids), each one's instrument (index) and body.
    enabled : bool
        Whether graspers grasp at all.

    Attributes
    ----------
    grasps : list of Grasp
        The grasps held now.
    releasing : list of Release
        The grasps letting go now (their load fading with the jaws' opening).
    """

    def __init__(self, instruments, geoms, geom_instrument, geom_body, enabled: bool = True):
        self.instruments = instruments
        self.enabled = bool(enabled)
        self._geoms = geoms
        self._geom_instrument = geom_instrument
        self._geom_body = geom_body
        self._has_jaws = any(ins.jaws is not None for ins in instruments)
        jaw_geom = np.zeros(len(geoms), dtype=bool)          # geoms on a grasper's jaw bodies
        for k, ins in enumerate(instruments):
            if ins.jaws is not None:
                jaw_geom |= (geom_instrument == k) & np.isin(geom_body, ins.jaws)
        self._jaw_geom = jaw_geom
        # per grasper (instrument index): its geom slots on jaw bodies (a mask over the slots),
        # and the slots of each jaw's geoms (for the opening): per-step lookups, no np.isin
        self._mine_jaw = {}
        self._jaw_slots = {}
        for k, ins in enumerate(instruments):
            if ins.jaws is not None:
                mine = geom_instrument == k
                self._mine_jaw[k] = mine & np.isin(geom_body, ins.jaws)
                self._jaw_slots[k] = [np.flatnonzero(mine & (geom_body == jaw)) for jaw in ins.jaws]
        self.grasps: list[Grasp] = []
        self.releasing: list[Release] = []
        self._held_key = ()           # the grasps behind the cached held() arrays
        self._held = None

    def release_all(self, model=None) -> None:
        """Forget every grasp; with ``model``, restore the jaw ranges they narrowed."""
        if model is not None:
            for g in self.grasps + [r.grasp for r in self.releasing]:
                _restore_stops(model, g)
        self.grasps = []
        self.releasing = []

    @property
    def active(self) -> bool:
        """Whether a grasp is held or letting go (the organ is loaded by it)."""
        return bool(self.grasps) or bool(self.releasing)

    def concerned(self, geoms) -> bool:
        """Whether this step's contacts (geom slots ``geoms``) can change a grasp."""
        return bool(self.grasps) or bool(self.releasing) or bool(self._jaw_geom[geoms].any())

    def update(self, model, data, contacts, warm, held_vertices, world_targets,
               solution=None) -> None:
        """Release grasps whose jaws opened; capture tissue that both jaws of a grasper press
        (a jaw presses where one of its points is squeezed now or was in contact at the last
        step) while its servo squeezes.

        The vertices are held at their current targets, those under the squeezed points and
        under every point the jaws loaded at the last step: the targets are the BEM's answer
        to the last step's loads, so holding them there with the other loads unchanged gives
        back the same nodal forces (no jump at the capture; the grip then changes with the
        grasper's motion only). A grasp ends when the jaws open :data:`GRASP_RELEASE_OPENING`
        beyond their capture distance, or when a jaw servo is commanded open of its stop by
        :data:`GRASP_RELEASE_COMMAND` or to the open end of its control range (the drive no
        longer squeezes; :func:`_commanded_open`): its load is then handed
        back as the jaws open (:class:`Release`, the module docstring); no grasp is taken while
        a servo is commanded open or the grasper is still letting go (no regrip while the jaws
        open).

        Parameters
        ----------
        contacts : mjbem.plugin.detection.Contacts
            This step's candidate points.
        warm : (w,) int
            The points in contact at the last step.
        held_vertices : callable
            ``held_vertices(points)``: the free points to hold for loaded points ``points``
            (the coarse vertices of their faces).
        world_targets : callable
            ``world_targets(points)``: their targets (m, world).
        solution : mjbem.plugin.solver.ContactSolution, optional
            The last step's loads (sorted points, forces on the organ): the load a grasp carried
            when it starts letting go (without it, a release lets go at once).
        """
        if not self.enabled:
            return
        if self.releasing:
            self._fade(model, data)
        kept = []
        for g in self.grasps:
            opened = self._opening(data, g.instrument) > g.opening + GRASP_RELEASE_OPENING
            commanded = any(_commanded_open(data, stop) > 0.0 for stop in g.ctrl_stops)
            if not (opened or commanded):
                kept.append(g)
            elif opened or solution is None:
                _restore_stops(model, g)
            else:
                self.releasing.append(Release(g, _point_forces(solution, g.points),
                                              float(data.time)))
                self._fade(model, data)
        self.grasps = kept
        cand, req, cgeom, un = contacts.points, contacts.required, contacts.geom, contacts.un
        if not self._has_jaws or not cand.size:
            return
        holding = {g.instrument for g in self.grasps} | {r.grasp.instrument for r in self.releasing}
        body = self._geom_body[cgeom]
        for k, ins in enumerate(self.instruments):
            if ins.jaws is None or k in holding:
                continue
            mine = self._mine_jaw[k][cgeom]
            squeezed = mine & (req + un > 0)
            # a jaw presses the tissue if one of its points is squeezed now or was in contact
            # at the last step: which jaw's points the solve loads can change from step to step
            # where a jaw spans few coarse points (a 4 mm jaw over 3 mm edges), so a squeeze
            # now by one jaw and one step ago by the other is both jaws pressing the tissue
            loaded = squeezed | (mine & np.isin(cand, warm))
            touched = set(body[loaded].tolist())
            if not (ins.jaws[0] in touched and ins.jaws[1] in touched):
                continue
            if not _servo_squeezes(model, data, ins):       # holding or opening: no grip
                continue
            # the held vertices: those under the squeezed points and under every point the jaws
            # loaded at the last step, so that all of the jaws' load moves onto the grasp
            verts = held_vertices(cand[loaded])
            if verts.size == 0:
                continue
            root = ins.root
            R = data.xmat[root].reshape(3, 3)
            local = (world_targets(verts) - data.xpos[root]) @ R
            grasp = Grasp(k, verts.astype(np.int64), int(root), local, self._opening(data, k))
            _narrow_jaw_ranges(model, data, ins, grasp)
            self.grasps.append(grasp)

    def fading(self):
        """The loads of the grasps letting go: held vertices (k,), their share of the load the
        grasp carried (k, 3, N, organ frame, on the organ) and the grasping instrument (k,), or
        None when nothing is letting go."""
        if not self.releasing:
            return None
        r = self.releasing
        return (np.concatenate([x.grasp.points for x in r]),
                np.concatenate([x.share * x.forces for x in r]),
                np.concatenate([np.full(len(x.grasp.points), x.grasp.instrument) for x in r]))

    def _fade(self, model, data) -> None:
        """The share of its load each release still hands to the organ: ``1 - p``, ``p`` the
        largest of the jaws' opening beyond capture over :data:`GRASP_RELEASE_OPENING`, each
        jaw servo's travel open of its stop over half the travel it is commanded, and the time
        since the release started over :data:`GRASP_RELEASE_TIME` (never growing back); at 0
        the release is over and the jaw ranges are restored."""
        kept = []
        for r in self.releasing:
            g = r.grasp
            p = max((self._opening(data, g.instrument) - g.opening) / GRASP_RELEASE_OPENING,
                    (float(data.time) - r.start) / GRASP_RELEASE_TIME)
            for stop in g.ctrl_stops:
                wanted = _commanded_open(data, stop)                # joint travel commanded
                if wanted > 0.0:
                    j = int(model.actuator_trnid[stop[0], 0])       # its stop: the range's low end
                    travel = float(data.qpos[model.jnt_qposadr[j]]) - float(model.jnt_range[j, 0])
                    p = max(p, travel / (0.5 * wanted))
            r.share = min(r.share, max(0.0, 1.0 - p))
            if r.share > 0.0:
                kept.append(r)
            else:
                _restore_stops(model, g)
        self.releasing = kept

    def held(self):
        """Grasped points, the body holding each, its position in that body's frame, and the
        grasping instrument (empty arrays when nothing is grasped)."""
        if not self.grasps:
            return _EMPTY_INT, _EMPTY_INT, np.zeros((0, 3)), _EMPTY_INT
        key = self._held_key
        if not (len(key) == len(self.grasps) and all(a is b for a, b in zip(key, self.grasps))):
            # built once per capture or release (the same arrays are returned while the grasps
            # last: callers must not write them)
            self._held = (np.concatenate([g.points for g in self.grasps]),
                          np.concatenate([np.full(len(g.points), g.body) for g in self.grasps]),
                          np.concatenate([g.local for g in self.grasps]),
                          np.concatenate([np.full(len(g.points), g.instrument) for g in self.grasps]))
            self._held_key = tuple(self.grasps)
        return self._held

    def _opening(self, data, k) -> float:
        """Distance (m) between the centres of a grasper's two jaws' contact geoms."""
        # the mean and norm of np.mean / np.linalg.norm (the same reductions), without their
        # per-call set-up: this runs every step a grasp is held
        xpos = data.geom_xpos
        a, b = (np.add.reduce(xpos[self._geoms[slots]], axis=0) / len(slots)
                for slots in self._jaw_slots[k])
        d = a - b
        return math.sqrt(d.dot(d))


def _narrow_jaw_ranges(model, data, ins, grasp) -> None:
    """Jaws on one hinge or slide joint stop closing at their current position (the held tissue)
    until the release.

    Two stops, both on the closing side (towards the lower end of the joint's range, 0: closed):
    the joint's range is narrowed, and the control range of each position servo on the joint
    (fixed gain, affine bias with position feedback) is narrowed to the control that holds the
    jaw there. The joint limit alone is soft (MuJoCo's default ``solref`` / ``solimp``): a servo
    commanded shut keeps pushing into it, and the jaw creeps past the stop by a fraction of a mm
    to more than a mm at 10 ms steps, into the tissue it holds (which is held in the grasper's
    root frame, not the jaw's). With the servo's command clamped at the stop (MuJoCo clamps
    ``ctrl`` to ``ctrlrange``) the drive holds the jaw there itself, at any timestep, and
    commanding it open of the stop releases the grasp at once (:data:`GRASP_RELEASE_COMMAND`).
    """
    for j, stop, a, c, slope in _jaw_servos(model, data, ins):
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


def _jaw_servos(model, data, ins):
    """The grasper's jaw joints (one limited slide or hinge per jaw body) at their current
    position ``q`` (clipped to the range), each as ``(joint, q, -1, nan, nan)`` followed by its
    position servos ``(joint, q, actuator, ctrl holding q, joint travel per ctrl)``."""
    out = []
    for jaw in ins.jaws:
        if model.body_jntnum[jaw] != 1:
            continue
        j = int(model.body_jntadr[jaw])
        if model.jnt_type[j] not in (2, 3) or not model.jnt_limited[j]:   # slide, hinge
            continue
        lo, hi = (float(x) for x in model.jnt_range[j])
        q = min(max(float(data.qpos[model.jnt_qposadr[j]]), lo), hi)
        out.append((j, q, -1, np.nan, np.nan))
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


def _commanded_open(data, ctrl_stop) -> float:
    """The joint travel (m or rad) a jaw servo is commanded open of the stop set at capture
    when that releases the grasp, else 0: beyond :data:`GRASP_RELEASE_COMMAND`, or at the open
    end of its original control range (jaws that took tissue nearly fully open, closer than
    :data:`GRASP_RELEASE_COMMAND` to that end, cannot be commanded further: fully open is
    the command to let go). A grasp is never taken with the command there
    (:func:`_servo_squeezes`)."""
    a, (clo, chi), limited, c, slope = ctrl_stop
    ctrl = float(data.ctrl[a])
    wanted = (ctrl - c) * slope
    if wanted > GRASP_RELEASE_COMMAND:
        return wanted
    at_open_end = limited and (ctrl >= chi if slope > 0 else ctrl <= clo)
    return wanted if at_open_end and wanted > 0.0 else 0.0


def _servo_squeezes(model, data, ins) -> bool:
    """Whether the jaws' position servos (if any) are all commanded closed of the jaws' current
    position by more than :data:`GRASP_RELEASE_COMMAND`: only a drive that squeezes takes the
    tissue. Jaws merely touching tissue on both sides (open jaws slid over an edge, a servo
    holding its position) or opening take nothing: a grasp taken with the jaws open would
    narrow their range at full opening, and no command could then open them past the release
    threshold."""
    return all((float(data.ctrl[a]) - c) * slope < -GRASP_RELEASE_COMMAND
               for _, _, a, c, slope in _jaw_servos(model, data, ins) if a >= 0)


def _point_forces(solution, points) -> np.ndarray:
    """The forces on the organ (N, organ frame) at ``points`` in ``solution`` (sorted points),
    zero where a point carried none."""
    f = np.zeros((len(points), 3))
    sp = solution.points
    if sp.size:
        i = np.minimum(np.searchsorted(sp, points), len(sp) - 1)
        hit = sp[i] == points
        f[hit] = solution.forces[i[hit]]
    return f


def _restore_stops(model, grasp) -> None:
    for j, rng in grasp.stops:
        model.jnt_range[j] = rng
    for a, rng, limited, _, _ in grasp.ctrl_stops:
        model.actuator_ctrlrange[a] = rng
        model.actuator_ctrllimited[a] = int(limited)
    grasp.stops = []
    grasp.ctrl_stops = []
