"""Contact wrenches on instruments with degrees of freedom, linearly implicit.

A mocap instrument only reads the organ's force (its sensor); a body that moves with joints (a
jaw on a slide, a probe on a servo) gets it through ``data.xfrc_applied``. With the stiffness
``K = -dW/dq`` of the active set (6 x 6 per body, force and torque) and the inverse inertia
``A = J M^-1 J^T`` of the bodies, ``W_applied = (I + dt^2 K A)^-1 (W - dt K (v + dt a_other))``
(:func:`implicit_forces`): backward Euler on the contact, stable for any stiffness and step,
exactly ``W`` at rest. :class:`BodyWrenches` applies it and takes last step's part back out.
"""

from __future__ import annotations

import numpy as np

__all__ = ["implicit_forces", "BodyWrenches", "has_dofs"]

_EMPTY_INT = np.zeros(0, np.int64)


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


class BodyWrenches:
    """The coupling's part of ``data.xfrc_applied``: applied each step, removed the next.

    Parameters
    ----------
    model : mujoco.MjModel
    pos, rot : (3,) float, (3, 3) float
        The organ frame in the world (origin, world-from-organ rotation).

    Attributes
    ----------
    bodies : (b,) int
        The bodies given a wrench at the last step.
    applied : (b, 6) float
        Their wrenches (force, torque about the centre of mass; N, N m, world frame).
    """

    def __init__(self, model, pos, rot):
        self.pos, self.rot = pos, rot
        self.body_dofs = np.array([has_dofs(model, b) for b in range(model.nbody)], dtype=bool)
        self._block_cache = {}        # owners with dofs -> (rot, K rows, kron(I, rot))
        self.reset()

    def reset(self) -> None:
        self.bodies = _EMPTY_INT
        self.applied = np.zeros((0, 6))

    def _blocks(self, dyn):
        """The rows of ``K`` of the owners ``dyn`` (indices into this step's owners) and
        ``kron(I_2n, R)`` (organ -> world per 3-vector of their n wrenches), built once per
        ``dyn`` (the per-step path)."""
        key = dyn.tobytes()
        hit = self._block_cache.get(key)
        if hit is None or hit[0] is not self.rot:
            dofs = (6 * dyn[:, None] + np.arange(6)).ravel()
            hit = self._block_cache[key] = (self.rot, dofs, np.kron(np.eye(2 * len(dyn)), self.rot))
        return hit[1], hit[2]

    def remove(self, data) -> None:
        """Take the last step's contribution out of ``xfrc_applied`` (users may set their own
        too)."""
        if self.bodies.size:
            data.xfrc_applied[self.bodies] -= self.applied     # distinct bodies (sorted owners)
            self.reset()

    def apply(self, model, data, owners, f_pts, f_org, f_owner, K, dt, targets) -> None:
        """Linearly implicit contact wrenches on the owner bodies with dofs.

        Parameters
        ----------
        owners : (o,) int
            The step's owner bodies (sorted MuJoCo ids).
        f_pts, f_org, f_owner
            The loaded points, the forces on the organ there (N, organ frame) and each one's
            owner (index into ``owners``).
        K : (6 o, 6 o) float
            ``-dW/dq`` of the owners (organ frame).
        dt : float
        targets : callable
            ``targets(points)``: where the loaded points are (organ frame, m), for the lever
            arms; called only when a body has dofs.
        """
        import mujoco

        self.remove(data)
        if not f_pts.size:
            return
        dyn = np.flatnonzero(self.body_dofs[owners])
        if not dyn.size:
            return
        R = self.rot
        bodies = owners[dyn]
        # wrench on each owner about its centre of mass, world frame
        force = np.zeros((len(owners), 3))
        np.add.at(force, f_owner, -f_org)
        arm = targets(f_pts) - ((data.xipos[owners] - self.pos) @ R)[f_owner]
        torque = np.zeros((len(owners), 3))
        np.add.at(torque, f_owner, _cross(arm, -f_org))
        wrench = np.concatenate((force @ R.T, torque @ R.T), axis=1)[dyn].ravel()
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
        dofs, Rb = self._blocks(dyn)                       # Rb: organ -> world, per 3-vector
        Kw = Rb @ K[np.ix_(dofs, dofs)] @ Rb.T
        applied = implicit_forces(wrench, Kw, A, v, dt, a_other).reshape(-1, 6)
        self.applied = applied
        self.bodies = bodies
        data.xfrc_applied[bodies] += applied                # distinct bodies (sorted owners)


def _cross(a, b):
    """``np.cross`` of (k, 3) arrays, the same products and differences without its
    broadcasting set-up (the per-step path)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out


def has_dofs(model, body) -> bool:
    """Whether a body moves with any joint (its own or an ancestor's)."""
    b = int(body)
    while b > 0:
        if model.body_dofnum[b] > 0:
            return True
        b = int(model.body_parentid[b])
    return False
