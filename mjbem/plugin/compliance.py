"""The contact compliance: the organ's own operator between its contact points.

``C[p, q]`` (3 x 3, m/N) is the displacement of point ``p`` per unit force at point ``q``, through
the barycentric map, the pressure mask and the BEM compliance, exactly as the organ computes its
targets. The contact solve needs it projected on the constraints' directions,
``A_ij = e_i^T C[p_i, p_j] e_j`` (:meth:`MaskedCompliance.constraint_matrix`, one compiled
gather whose cost grows with the touched area).
"""

from __future__ import annotations

import numpy as np

from mjbem.plugin import solve_kernels
from mjbem.plugin.interface import CoupledOrgan
from mjbem.plugin.points import ContactPoints

__all__ = ["MaskedCompliance"]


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
        #: (p, 3) float: the points' barycentric weights, zero on held corners (what moves)
        self.free_weights = self._weights
        self._corners = np.ascontiguousarray(points.corners, dtype=np.int64)
        self._vmark = np.zeros(len(fixed), np.int64)     # scratch of the compiled gather
        self._vslot = np.zeros(len(fixed), np.int64)
        self._stamp = np.zeros(1, np.int64)

    @classmethod
    def of_organ(cls, organ: CoupledOrgan, points: ContactPoints) -> "MaskedCompliance":
        """The operator an :class:`mjbem.organ.organ.Organ` steps with (shared, not copied)."""
        response = organ.response
        if response is None:
            response = organ.compliance
            if organ.mask is not None:
                response = response.masked(organ.mask.matrix)
        return cls(response, points)

    @property
    def young_modulus(self) -> float:
        return self._E

    def constraint_matrix(self, points, directions, *, checked: bool = True):
        """``A_ij = e_i^T C[p_i, p_j] e_j`` for constraints on ``points`` along ``directions``.

        Computed at the vertex level: ``A = Y X Y^T`` with ``X`` the compliance between the
        touched points' face corners (one gather of ``(3 v)^2`` entries) and ``Y`` the sparse
        map of each constraint onto its corners (barycentric weight times direction), so the
        cost grows with the touched area, not with the number of points squared times 81. One
        compiled call (:func:`mjbem.plugin.solve_kernels.capacitance`).

        Parameters
        ----------
        points : (c,) int
        directions : (c, 3) float
        checked : bool
            Whether to check and convert the arguments; False for callers whose points come
            from the detection (int64, in range) and directions C-contiguous float64 (c, 3).

        Returns
        -------
        A : (c, c) float (m/N)
        """
        if not checked:
            return solve_kernels.capacitance(self._unit, self._position, self._corners,
                                             self._weights, points, directions, 1.0 / self._E,
                                             self._vmark, self._vslot, self._stamp)
        points = np.ascontiguousarray(points, dtype=np.int64)
        if len(points) == 0:
            return np.zeros((0, 0))
        if points.min() < 0 or points.max() >= len(self.points):
            raise ValueError(f"points must index the {len(self.points)} contact points")
        directions = np.ascontiguousarray(directions, dtype=float).reshape(len(points), 3)
        return solve_kernels.capacitance(self._unit, self._position, self._corners, self._weights,
                                         points, directions, 1.0 / self._E, self._vmark,
                                         self._vslot, self._stamp)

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
