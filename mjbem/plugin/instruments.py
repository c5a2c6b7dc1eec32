"""The instruments as the organ coupling sees them, and the check of their inputs each step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["Instrument", "InstrumentInputs"]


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
    root : int
        Its root body (MuJoCo id; -1: the first contact geom's body).
    """

    name: str
    geoms: np.ndarray
    jaws: tuple | None = None
    root: int = -1


class InstrumentInputs:
    """What the user sets for the instruments before a step: the mocap poses of their bodies
    (``data.mocap_pos``, ``data.mocap_quat``) and the controls of the actuators that drive them
    (``data.ctrl``). :meth:`check` raises a ValueError naming the instrument and the field when
    one of them is NaN or infinite (MuJoCo would carry a NaN pose into the contact, where it
    reads as no contact at all, or zero a bad control with only a warning counter).

    One sum over the few values is the per-step cost (a NaN or an infinity survives the sum);
    the values are looked at one by one only when it is not finite.

    Parameters
    ----------
    model : mujoco.MjModel
    instruments : list of Instrument
    """

    def __init__(self, model, instruments):
        self.names = [ins.name for ins in instruments]
        mocap, mocap_owner, act, act_owner = [], [], [], []
        for k, ins in enumerate(instruments):
            root = ins.root if ins.root >= 0 else (int(model.geom_bodyid[ins.geoms[0]])
                                                   if len(ins.geoms) else -1)
            if root < 0:
                continue
            bodies = _subtree(model, root)
            for b in bodies:
                if model.body_mocapid[b] >= 0:
                    mocap.append(int(model.body_mocapid[b]))
                    mocap_owner.append(k)
            for a in range(model.nu):
                if _actuated_body(model, a) in bodies:
                    act.append(a)
                    act_owner.append(k)
        self.mocap, self.mocap_owner = _sorted(mocap, mocap_owner)
        self.actuators, self.actuator_owner = _sorted(act, act_owner)
        self._mocap_rows = _rows(self.mocap)
        self._actuator_rows = _rows(self.actuators)

    def check(self, data) -> None:
        """ValueError when an instrument's mocap pose or control is not finite."""
        total = 0.0
        m, a = self._mocap_rows, self._actuator_rows
        if m is not None:
            total += sum(data.mocap_pos[m].ravel().tolist()) + sum(data.mocap_quat[m].ravel().tolist())
        if a is not None:
            total += sum(data.ctrl[a].tolist())
        if not math.isfinite(total):
            self._name_the_culprit(data)

    def _name_the_culprit(self, data) -> None:
        for field, rows, owner in (("mocap_pos", self.mocap, self.mocap_owner),
                                   ("mocap_quat", self.mocap, self.mocap_owner),
                                   ("ctrl", self.actuators, self.actuator_owner)):
            values = getattr(data, field)
            if not rows.size:
                continue
            bad = ~np.isfinite(values[rows].reshape(len(rows), -1)).all(axis=1)
            if bad.any():
                r = int(np.flatnonzero(bad)[0])
                what = "pose" if field.startswith("mocap") else "control"
                raise ValueError(f"instrument {self.names[owner[r]]!r}: data.{field}[{int(rows[r])}] "
                                 f"is not finite ({values[rows[r]]!r}); set a finite {what} "
                                 "before the step")
        # finite values whose sum overflowed: nothing to report


def _sorted(rows, owner):
    rows, owner = np.asarray(rows, dtype=np.int64), np.asarray(owner, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    return rows[order], owner[order]


def _rows(rows):
    """A slice for contiguous rows (the cheap read), else the rows; None when there are none."""
    if not rows.size:
        return None
    if np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
        return slice(int(rows[0]), int(rows[0]) + rows.size)
    return rows


def _subtree(model, root) -> set:
    """The bodies of ``root``'s subtree (MuJoCo ids)."""
    out = {int(root)}
    for b in range(int(root) + 1, model.nbody):       # parents come before their children
        if int(model.body_parentid[b]) in out:
            out.add(b)
    return out


def _actuated_body(model, a) -> int:
    """The body an actuator drives (its joint's, site's or body's), -1 for tendons and others."""
    trn, target = int(model.actuator_trntype[a]), int(model.actuator_trnid[a, 0])
    if target < 0:
        return -1
    if trn in (0, 1):                                 # joint, joint in parent
        return int(model.jnt_bodyid[target])
    if trn == 4:                                      # site
        return int(model.site_bodyid[target])
    if trn == 5:                                      # body
        return target
    return -1
