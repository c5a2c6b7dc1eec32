"""The contact solve: unilateral contacts and grasp constraints on the organ's compliance.

The touched points solve ``A z >= rhs, z >= 0, z (A z - rhs) = 0`` (frictionless contacts, never
adhesive) and ``A z = rhs`` (grasped points), ``A`` the capacitance matrix of the constraints on
the organ's own operator (:meth:`mjbem.plugin.compliance.MaskedCompliance.constraint_matrix`), by
an active set, with projected Gauss-Seidel when nearly dependent points make the pivots cycle
(:func:`solve_contacts`); the kernels are :mod:`mjbem.plugin.solve_kernels`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjbem.constants import TINY
from mjbem.plugin import solve_kernels

__all__ = ["ContactSolution", "solve_contacts", "MAX_ACTIVE_SET_ITERATIONS", "PGS_SWEEPS",
           "RANK_RTOL", "BLOCK_ITERATIONS", "COMPLEMENTARITY_RTOL", "REGULARIZATION"]

#: Active-set solves stop after this many changes of the active set.
MAX_ACTIVE_SET_ITERATIONS = 30
#: Sweeps of the projected Gauss-Seidel fallback of the active set.
PGS_SWEEPS = 2000
#: Relative singular-value cutoff of the capacitance solves (``lstsq``'s ``rcond``) and of the
#: stiffness: points close together on one coarse face constrain the same few vertex
#: displacements, and a plain solve would give huge, opposite forces on them.
RANK_RTOL = 1.0e-4
#: The first active-set iterations change every violating constraint at once.
BLOCK_ITERATIONS = 8
#: Complementarity tolerance relative to the largest required indentation.
COMPLEMENTARITY_RTOL = 1.0e-9
#: Tikhonov regularization of the capacitance matrix, relative to its mean diagonal: makes the
#: solve well posed when points are (nearly) dependent, e.g. several particles on one face.
REGULARIZATION = 1.0e-9

_EMPTY_K = np.zeros((0, 0))
_EMPTY_K.flags.writeable = False


@dataclasses.dataclass
class ContactSolution:
    """Result of :func:`solve_contacts`.

    Attributes
    ----------
    points : (k,) int
        Contact points that carry force, sorted (a point pressed and grasped at once appears
        once per load).
    forces : (k, 3) float
        Forces on the organ at those points (N), organ frame.
    owner : (k,) int
        The body each force belongs to, as an index into the step's owner bodies (the sorted
        MuJoCo ids of the instrument bodies that press or hold the organ).
    stiffness : (6 b, 6 b) float
        ``K = -dW/dq`` of the owner bodies with dofs (force and torque about each body's centre
        of mass, organ frame; see :func:`solve_contacts`), empty when none has dofs.
    iterations : int
        Active-set changes.
    """

    points: np.ndarray
    forces: np.ndarray
    owner: np.ndarray
    stiffness: np.ndarray
    iterations: int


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
    z, A, active, iterations, gave_up, tol = solve_kernels.contacts(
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
        keep = w > RANK_RTOL * max(float(w.max()), TINY)
        GV = G[active].T @ V[:, keep]
        K = (GV / w[keep]) @ GV.T
    return z, K, iterations, active


def _pgs(A, rhs, uni, z0, sweeps, tol):
    """Projected Gauss-Seidel (:func:`mjbem.plugin.solve_kernels.pgs`) from ``z0``."""
    return solve_kernels.pgs(np.ascontiguousarray(A), rhs.astype(float), uni.astype(np.bool_),
                             z0.astype(float).copy(), int(sweeps), float(tol))
