"""Kelvin's fundamental solution of isotropic linear elastostatics (the BEM kernels).

For a unit point force at a source point ``x`` in direction ``l``, the displacement and the traction
at a field point ``y`` with unit normal ``n`` are (``r = |y - x|``, ``r_,i = (y - x)_i / r``,
``dr/dn = r_,i n_i``)::

    u*_lk = [(3 - 4 nu) delta_lk + r_,l r_,k] / (16 pi (1 - nu) mu r)
    p*_lk = -[dr/dn ((1 - 2 nu) delta_lk + 3 r_,l r_,k) - (1 - 2 nu)(r_,l n_k - r_,k n_l)]
            / (8 pi (1 - nu) r^2)

(Zhu & Gu's eq. 3 prints ``delta_ij``; it is ``delta_lk``.) Row index ``l`` is the direction of the
point force, column index ``k`` the component of the displacement or traction. Both kernels are
smooth for ``r > 0``; ``u*`` is weakly singular (1/r) and ``p*`` strongly singular (1/r^2).

The kernels here are for a unit shear modulus: the displacement kernel scales with ``1/mu``, the
traction kernel does not depend on ``mu``. The same functions give an exact elastostatic field for
manufactured solutions (:func:`point_force_field`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["displacement_kernel", "traction_kernel", "point_force_field", "shear_modulus"]


def shear_modulus(young_modulus: float, poisson_ratio: float) -> float:
    """Shear modulus ``mu = E / (2 (1 + nu))`` (Pa)."""
    return young_modulus / (2.0 * (1.0 + poisson_ratio))


def displacement_kernel(d: np.ndarray, poisson_ratio: float) -> np.ndarray:
    """Kelvin displacement kernel ``u*`` for a unit shear modulus.

    Parameters
    ----------
    d : (..., 3) float
        Field point minus source point, ``y - x`` (m); must be non-zero.
    poisson_ratio : float

    Returns
    -------
    (..., 3, 3) float
        ``u*[..., l, k]``: displacement component ``k`` at ``y`` per unit force along ``l`` at ``x``
        (m/N times Pa, i.e. 1/m, for ``mu = 1``).
    """
    nu = poisson_ratio
    r = np.linalg.norm(d, axis=-1)
    rhat = d / r[..., None]
    scale = 1.0 / (16.0 * np.pi * (1.0 - nu) * r)
    outer = rhat[..., :, None] * rhat[..., None, :]
    return scale[..., None, None] * ((3.0 - 4.0 * nu) * np.eye(3) + outer)


def traction_kernel(d: np.ndarray, normal: np.ndarray, poisson_ratio: float) -> np.ndarray:
    """Kelvin traction kernel ``p*`` on a surface of unit normal ``normal`` at the field point.

    Parameters
    ----------
    d : (..., 3) float
        Field point minus source point, ``y - x`` (m); must be non-zero.
    normal : (..., 3) float
        Unit outward normal at the field point.
    poisson_ratio : float

    Returns
    -------
    (..., 3, 3) float
        ``p*[..., l, k]``: traction component ``k`` at ``y`` per unit force along ``l`` at ``x``
        (1/m^2).
    """
    nu = poisson_ratio
    r = np.linalg.norm(d, axis=-1)
    rhat = d / r[..., None]
    drdn = np.einsum("...i,...i->...", rhat, normal)
    outer = rhat[..., :, None] * rhat[..., None, :]
    skew = rhat[..., :, None] * normal[..., None, :] - normal[..., :, None] * rhat[..., None, :]
    bracket = drdn[..., None, None] * ((1.0 - 2.0 * nu) * np.eye(3) + 3.0 * outer)
    bracket = bracket - (1.0 - 2.0 * nu) * skew
    return -bracket / (8.0 * np.pi * (1.0 - nu) * r**2)[..., None, None]


def point_force_field(
    points: np.ndarray,
    normals: np.ndarray,
    source: np.ndarray,
    force: np.ndarray,
    young_modulus: float,
    poisson_ratio: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact displacement and surface traction of a point force in an infinite elastic space.

    With the source outside a body, the restriction of this field to the body is an exact solution
    of Navier's equation without body force: a manufactured solution for BEM tests.

    Parameters
    ----------
    points : (m, 3) float
        Field points (m), none equal to ``source``.
    normals : (m, 3) float
        Unit outward normals of the surface at ``points``.
    source : (3,) float
        Location of the point force (m).
    force : (3,) float
        The point force (N).
    young_modulus, poisson_ratio : float
        Material (Pa, dimensionless).

    Returns
    -------
    u : (m, 3) float
        Displacement (m).
    t : (m, 3) float
        Traction ``sigma . n`` on the surface (Pa).
    """
    d = np.asarray(points, float) - np.asarray(source, float)
    force = np.asarray(force, float)
    mu = shear_modulus(young_modulus, poisson_ratio)
    u = np.einsum("l,mlk->mk", force, displacement_kernel(d, poisson_ratio)) / mu
    t = np.einsum("l,mlk->mk", force, traction_kernel(d, np.asarray(normals, float), poisson_ratio))
    return u, t
