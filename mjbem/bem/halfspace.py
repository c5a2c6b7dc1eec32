"""The elastic half-space under surface loads (Boussinesq, Cerruti): the local response of a
contact patch that a coarse boundary element mesh cannot resolve.

A load spread over a patch of radius ``a`` displaces the surface under it by about ``F / (a E*)``
(``E* = E / (1 - nu^2)``): the stiffness a tool feels is set by its patch. A coarse BEM sees the
same force as nodal forces on its linear (hat-shaped) tractions, spread over an element star,
and is as stiff as that star is wide. Both answers agree far from the load (both tend to
Boussinesq's point-load field ``F / (pi E* r)``); near it, the difference between the patch's
half-space displacement and the hat traction's half-space displacement is the sub-element
remainder that a contact must add to the coarse operator (:mod:`mjbem.plugin.patch`).

All displacements here are per unit force and times ``E*``: ``E* u_z / F`` (1/m); multiply by
``F / E*``. The tangential (Cerruti) response of a patch at its centre is the normal one times
``(2 - nu) / (2 (1 - nu))`` (exact at the centre of an axisymmetric patch; the normal-tangential
coupling, proportional to ``1 - 2 nu``, vanishes there by symmetry).

References: K. L. Johnson, *Contact Mechanics* (1985), sections 3.2-3.4 (eqs. 3.29, 3.36-3.42).
"""

from __future__ import annotations

import numpy as np
from scipy.special import ellipe, ellipk

from mjbem.constants import TINY

__all__ = [
    "hertz_normal",
    "punch_normal",
    "disc_normal",
    "point_normal",
    "tangential_factor",
    "hat_normal",
]


def _radii(r, a):
    r = np.abs(np.asarray(r, dtype=float))
    a = np.asarray(a, dtype=float)
    if np.any(~(a > 0.0)):
        raise ValueError(f"patch radius must be > 0 (m); got {a!r}")
    return np.broadcast_arrays(r, a)


def hertz_normal(r, a):
    """``E* u_z / F`` at distance ``r`` (m) from the centre of Hertz's pressure
    ``p0 sqrt(1 - r^2 / a^2)`` of radius ``a`` (m), resultant ``F`` (Johnson eqs. 3.41-3.42).

    At the centre ``3 / (4 a)``: a rigid sphere of radius ``R`` then indents by ``a^2 / R``.
    """
    r, a = _radii(r, a)
    inside = r <= a
    out = np.empty(r.shape)
    ri, ai = r[inside], a[inside]
    out[inside] = 3.0 * (2.0 * ai**2 - ri**2) / (8.0 * ai**3)
    ro, ao = r[~inside], a[~inside]
    out[~inside] = 3.0 / (4.0 * np.pi * ao**3) * ((2.0 * ao**2 - ro**2) * np.arcsin(ao / ro)
                                                 + ao * np.sqrt(ro**2 - ao**2))
    return out


def punch_normal(r, a):
    """``E* u_z / F`` for the rigid flat punch of radius ``a`` (pressure
    ``F / (2 pi a sqrt(a^2 - r^2))``): ``1 / (2 a)`` under it, ``asin(a / r) / (pi a)`` outside
    (Johnson eqs. 3.36-3.37; Boussinesq's ``F = 2 a E* d``)."""
    r, a = _radii(r, a)
    return np.where(r <= a, 0.5 / a, np.arcsin(np.minimum(a / np.maximum(r, TINY), 1.0)) / (np.pi * a))


def disc_normal(r, a):
    """``E* u_z / F`` for a uniform pressure ``F / (pi a^2)`` on a disc of radius ``a``
    (Johnson eq. 3.29): ``4 E(r / a) / (pi^2 a)`` inside (``2 / (pi a)`` at the centre),
    ``4 r / (pi^2 a^2) [E(a / r) - (1 - a^2 / r^2) K(a / r)]`` outside (complete elliptic
    integrals of modulus ``k``; scipy's take ``m = k^2``)."""
    r, a = _radii(r, a)
    out = np.empty(r.shape)
    inside = r < a
    k2 = (r[inside] / a[inside]) ** 2
    out[inside] = 4.0 * ellipe(k2) / (np.pi**2 * a[inside])
    ro, ao = r[~inside], a[~inside]
    m = (ao / np.maximum(ro, TINY)) ** 2
    # K diverges at m = 1 but (1 - m) K(m) -> 0: the rim value is 4 / (pi^2 a)
    km = np.where(m < 1.0, (1.0 - m) * ellipk(np.minimum(m, 1.0 - 1e-16)), 0.0)
    out[~inside] = 4.0 * ro / (np.pi**2 * ao**2) * (ellipe(m) - km)
    return out


def point_normal(r):
    """``E* u_z / F`` of Boussinesq's point load: ``1 / (pi r)`` (infinite at ``r = 0``)."""
    r = np.abs(np.asarray(r, dtype=float))
    with np.errstate(divide="ignore"):
        return 1.0 / (np.pi * r)


def tangential_factor(poisson_ratio: float) -> float:
    """Tangential over normal compliance at the centre of an axisymmetric patch:
    ``(2 - nu) / (2 (1 - nu))`` (Cerruti against Boussinesq; 1.5 at ``nu = 0.5``)."""
    nu = float(poisson_ratio)
    return (2.0 - nu) / (2.0 * (1.0 - nu))


# --------------------------------------------------------------------------------------------
# the half-space response of the BEM's own hat-shaped tractions
# --------------------------------------------------------------------------------------------

_GAUSS = np.polynomial.legendre.leggauss(8)
_GX = 0.5 * (_GAUSS[0] + 1.0)
_GW = 0.5 * _GAUSS[1]


def _triangle_inverse_distance(x, tri, corner):
    """``int_T phi(xi) / |x - xi| dA`` over triangle ``tri (3, 3)`` for the hat ``phi`` that is
    1 at vertex ``corner`` (0, 1 or 2) and 0 at the others; ``x (3,)`` on or near the triangle.

    The triangle is cut into three with apex at ``x``'s projection onto its plane (signed,
    so the apex may lie outside); each piece is integrated in Duffy coordinates, where the
    ``1 / r`` singularity at the apex cancels against the Jacobian.
    """
    p0, p1, p2 = tri
    n = np.cross(p1 - p0, p2 - p0)
    twice = np.linalg.norm(n)
    n = n / max(twice, TINY)
    h = float((x - p0) @ n)
    apex = x - h * n
    # barycentric coordinates of points on the triangle's plane: phi_corner is linear there
    edges = ((p1, p2), (p2, p0), (p0, p1))
    total = 0.0
    u, v = np.meshgrid(_GX, _GX, indexing="ij")
    w = np.outer(_GW, _GW)
    for b, c in edges:
        signed = float(np.cross(b - apex, c - apex) @ n)      # twice the signed sub-area
        if abs(signed) <= 1e-14 * twice:
            continue
        # xi(u, v) = apex + u (b - apex + v (c - b)), Jacobian u |signed|
        d = (b - apex)[None, None, :] + v[..., None] * (c - b)[None, None, :]
        xi = apex + u[..., None] * d
        dist = np.sqrt(np.einsum("ijk,ijk->ij", u[..., None] * d, u[..., None] * d) + h * h)
        phi = _hat(xi, tri, corner, n, twice)
        jac = u * signed
        with np.errstate(invalid="ignore", divide="ignore"):
            integrand = np.where(dist > TINY, phi * jac / dist, phi * np.abs(signed)
                                 / np.maximum(np.sqrt(np.einsum("ijk,ijk->ij", d, d)), TINY))
        total += float(np.sum(w * integrand))
    return total


def _hat(xi, tri, corner, n, twice):
    """The linear hat of ``corner`` at points ``xi (..., 3)`` on the triangle's plane."""
    a, b = tri[(corner + 1) % 3], tri[(corner + 2) % 3]
    return np.einsum("...k,k->...", np.cross(b - a, xi - a), n) / twice


def hat_normal(vertices, faces, vertex: int, x) -> float:
    """``E* u_z / F`` at surface point ``x (3,)`` (m) of the BEM's traction for a unit nodal
    force at ``vertex``: the hat ``phi_vertex / a_vertex`` over the vertex's star (``a`` its
    lumped area, ``integral phi``), on a half-space: ``(1 / pi) int phi / |x - xi| dA / a``.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    vertex : int
    x : (3,) float
        A point on or near the star (its nearest plane is taken per triangle).

    Returns
    -------
    float (1/m)
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    x = np.asarray(x, dtype=float)
    star = np.flatnonzero((f == vertex).any(axis=1))
    if not star.size:
        raise ValueError(f"vertex {vertex} is on no face")
    integral, area = 0.0, 0.0
    for face in star:
        tri = v[f[face]]
        corner = int(np.flatnonzero(f[face] == vertex)[0])
        integral += _triangle_inverse_distance(x, tri, corner)
        area += 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0])) / 3.0
    return integral / (np.pi * area)
