"""Grasping: tissue squeezed by both jaws of a grasper follows the grasper until the jaws open.

When both jaws of a grasper press tissue (and its jaw servo is not commanded open), the coarse
vertices under the jaws' loaded points are held rigidly in the grasper's root frame (bilateral
rows of the contact solve), where the contacts left them: with the same other loads that
reproduces the contact forces that put them there (the BEM is linear and the jaws' load lies on
the held vertices), so the capture itself makes no force jump. The jaws stop where they took the
tissue: the joint range is narrowed and, for position servos, so is the control range (a joint
limit alone is soft, and a servo squeezing into it lets the jaw creep past the stop into the
tissue it holds). Commanding the servo open of the stop, or opening the jaws 1 mm, lets go at
once, and the organ recovers with its viscosity.

This is the one place that writes the model: ``model.jnt_range`` and
``model.actuator_ctrlrange`` / ``actuator_ctrllimited`` of the jaws, narrowed at a capture and
restored at the release (or by :meth:`Grasping.release_all`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Grasp", "Grasping", "GRASP_RELEASE_OPENING", "GRASP_RELEASE_COMMAND"]

#: A grasp is released when the jaws open this much (m) beyond their distance at capture.
GRASP_RELEASE_OPENING = 1.0e-3
#: ... or when the moving jaw's position servo is commanded this far (m or rad of its joint)
#: open of the stop set at capture: the drive no longer squeezes, the grip is gone.
GRASP_RELEASE_COMMAND = 2.0e-4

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
        self.grasps: list[Grasp] = []

    def release_all(self, model=None) -> None:
        """Forget every grasp; with ``model``, restore the jaw ranges they narrowed."""
        if model is not None:
            for g in self.grasps:
                _restore_stops(model, g)
        self.grasps = []

    def concerned(self, geoms) -> bool:
        """Whether this step's contacts (geom slots ``geoms``) can change a grasp."""
        return bool(self.grasps) or bool(self._jaw_geom[geoms].any())

    def update(self, model, data, contacts, warm, held_vertices, world_targets) -> None:
        """Release grasps whose jaws opened; capture tissue that both jaws of a grasper press.

        The vertices are held at their current targets, those under the squeezed points and
        under every point the jaws loaded at the last step: the targets are the BEM's answer
        to the last step's loads, so holding them there with the other loads unchanged gives
        back the same nodal forces (no jump at the capture; the grip then changes with the
        grasper's motion only). A grasp ends when the jaws open :data:`GRASP_RELEASE_OPENING`
        beyond their capture distance, or when a jaw servo is commanded open of its stop by
        :data:`GRASP_RELEASE_COMMAND` (at once: the drive no longer squeezes); no grasp is
        taken while a servo is commanded open (no regrip while the jaws open).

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
        """
        if not self.enabled:
            return
        kept = []
        for g in self.grasps:
            opened = self._opening(data, g.instrument) > g.opening + GRASP_RELEASE_OPENING
            commanded = any((float(data.ctrl[a]) - c) * slope > GRASP_RELEASE_COMMAND
                            for a, _, _, c, slope in g.ctrl_stops)
            if not (opened or commanded):
                kept.append(g)
            else:
                _restore_stops(model, g)
        self.grasps = kept
        cand, req, cgeom, un = contacts.points, contacts.required, contacts.geom, contacts.un
        if not self._has_jaws or not cand.size:
            return
        holding = {g.instrument for g in self.grasps}
        body = self._geom_body[cgeom]
        for k, ins in enumerate(self.instruments):
            if ins.jaws is None or k in holding:
                continue
            mine = (self._geom_instrument[cgeom] == k) & np.isin(body, ins.jaws)
            squeezed = mine & (req + un > 0)
            touched = set(body[squeezed].tolist())
            if not (ins.jaws[0] in touched and ins.jaws[1] in touched):
                continue
            if _servo_opens(model, data, ins):              # opening: no grip (nor regrip)
                continue
            # the held vertices: those under the squeezed points and under every point the jaws
            # loaded at the last step, so that all of the jaws' load moves onto the grasp
            loaded = squeezed | (mine & np.isin(cand, warm))
            verts = held_vertices(cand[loaded])
            if verts.size == 0:
                continue
            root = ins.root
            R = data.xmat[root].reshape(3, 3)
            local = (world_targets(verts) - data.xpos[root]) @ R
            grasp = Grasp(k, verts.astype(np.int64), int(root), local, self._opening(data, k))
            _narrow_jaw_ranges(model, data, ins, grasp)
            self.grasps.append(grasp)

    def held(self):
        """Grasped points, the body holding each, its position in that body's frame, and the
        grasping instrument (empty arrays when nothing is grasped)."""
        if not self.grasps:
            return _EMPTY_INT, _EMPTY_INT, np.zeros((0, 3)), _EMPTY_INT
        return (np.concatenate([g.points for g in self.grasps]),
                np.concatenate([np.full(len(g.points), g.body) for g in self.grasps]),
                np.concatenate([g.local for g in self.grasps]),
                np.concatenate([np.full(len(g.points), g.instrument) for g in self.grasps]))

    def _opening(self, data, k) -> float:
        """Distance (m) between the centres of a grasper's two jaws' contact geoms."""
        ins = self.instruments[k]
        mine = self._geom_instrument == k
        centres = [data.geom_xpos[self._geoms[mine & (self._geom_body == jaw)]].mean(axis=0)
                   for jaw in ins.jaws]
        return float(np.linalg.norm(centres[0] - centres[1]))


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


def _servo_opens(model, data, ins) -> bool:
    """Whether a jaw's position servo is commanded open of the jaw's current position by more
    than :data:`GRASP_RELEASE_COMMAND` (the drive does not squeeze: no capture)."""
    return any((float(data.ctrl[a]) - c) * slope > GRASP_RELEASE_COMMAND
               for _, _, a, c, slope in _jaw_servos(model, data, ins) if a >= 0)


def _restore_stops(model, grasp) -> None:
    for j, rng in grasp.stops:
        model.jnt_range[j] = rng
    for a, rng, limited, _, _ in grasp.ctrl_stops:
        model.actuator_ctrlrange[a] = rng
        model.actuator_ctrllimited[a] = int(limited)
    grasp.stops = []
    grasp.ctrl_stops = []
