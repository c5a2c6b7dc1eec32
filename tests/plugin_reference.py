"""NumPy references of the plugin's compiled contact geometry (:mod:`mjbem.plugin.kernels`).

The runtime uses the compiled kernels only (:func:`mjbem.plugin.geometry.line_interval`,
:func:`~mjbem.plugin.geometry.outward_normal`); these are the same formulas written with array
operations, against which ``tests/test_coupling.py`` checks them.
"""

from __future__ import annotations

import numpy as np

from mjbem.constants import TINY

_NAN = np.nan


def _quadratic_interval(a, b, c):
    """Roots ``lo <= hi`` of ``a s^2 + 2 b s + c = 0`` (NaN where none; ``a > 0`` assumed or 0)."""
    disc = b * b - a * c
    ok = (disc >= 0) & (a > TINY)
    root = np.sqrt(np.where(ok, disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        lo = np.where(ok, (-b - root) / a, _NAN)
        hi = np.where(ok, (-b + root) / a, _NAN)
    return lo, hi


def _slab(w, n, half):
    """Interval of ``s`` where ``|w + s n| <= half`` componentwise (NaN where empty).

    w, n : (m, k); half : (k,)
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - w) / n
        t2 = (half - w) / n
    inside = np.abs(w) <= half
    parallel = np.abs(n) < TINY
    lo_k = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi_k = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    lo, hi = lo_k.max(axis=1), hi_k.min(axis=1)
    empty = lo > hi
    return np.where(empty, _NAN, lo), np.where(empty, _NAN, hi)


def _intersect(a, b):
    """Intersection of two intervals; NaN (empty) propagates."""
    lo = np.maximum(a[0], b[0])
    hi = np.minimum(a[1], b[1])
    bad = ~(lo <= hi)
    return np.where(bad, _NAN, lo), np.where(bad, _NAN, hi)


def _union(a, b):
    """Hull of two intervals that overlap (parts of one convex shape); NaN-aware."""
    return np.fmin(a[0], b[0]), np.fmax(a[1], b[1])


def line_interval(kind: int, size, pos, mat, points, directions):
    """:func:`mjbem.plugin.geometry.line_interval` (same arguments and results), in NumPy."""
    R = np.asarray(mat, dtype=float).reshape(3, 3)
    w = (np.asarray(points, dtype=float) - np.asarray(pos, dtype=float)) @ R  # local coordinates
    n = np.asarray(directions, dtype=float) @ R
    size = np.asarray(size, dtype=float)
    if kind == 2:  # sphere
        r = size[0]
        return _quadratic_interval(np.einsum("ij,ij->i", n, n), np.einsum("ij,ij->i", n, w),
                                   np.einsum("ij,ij->i", w, w) - r * r)
    if kind == 4:  # ellipsoid: scale to the unit sphere (s is unchanged)
        ws, ns = w / size, n / size
        return _quadratic_interval(np.einsum("ij,ij->i", ns, ns), np.einsum("ij,ij->i", ns, ws),
                                   np.einsum("ij,ij->i", ws, ws) - 1.0)
    if kind == 6:  # box
        return _slab(w, n, size[:3])
    if kind in (3, 5):  # capsule / cylinder: axis z, radius size[0], half-length size[1]
        r, half = size[0], size[1]
        side = _quadratic_interval(n[:, 0] ** 2 + n[:, 1] ** 2, n[:, 0] * w[:, 0] + n[:, 1] * w[:, 1],
                                   w[:, 0] ** 2 + w[:, 1] ** 2 - r * r)
        # A line parallel to the axis: inside the infinite cylinder for all s if within r.
        axial = (n[:, 0] ** 2 + n[:, 1] ** 2) <= TINY
        within = (w[:, 0] ** 2 + w[:, 1] ** 2) <= r * r
        side = (np.where(axial & within, -np.inf, side[0]), np.where(axial & within, np.inf, side[1]))
        body = _intersect(side, _slab(w[:, 2:3], n[:, 2:3], np.array([half])))
        if kind == 5:
            return body
        caps = []
        for z in (half, -half):
            c = w.copy()
            c[:, 2] -= z
            caps.append(_quadratic_interval(np.einsum("ij,ij->i", n, n), np.einsum("ij,ij->i", n, c),
                                            np.einsum("ij,ij->i", c, c) - r * r))
        return _union(_union(body, caps[0]), caps[1])
    raise ValueError(f"geom type {kind} is not supported for organ contact")


def outward_normal(kind: int, size, pos, mat, points):
    """:func:`mjbem.plugin.geometry.outward_normal` (same arguments and results), in NumPy."""
    R = np.asarray(mat, dtype=float).reshape(3, 3)
    w = (np.asarray(points, dtype=float) - np.asarray(pos, dtype=float)) @ R
    size = np.asarray(size, dtype=float)
    if kind == 2:
        g = w
        inside = np.einsum("ij,ij->i", w, w) < size[0] ** 2
    elif kind == 3:
        axis = np.zeros_like(w)
        axis[:, 2] = np.clip(w[:, 2], -size[1], size[1])
        g = w - axis
        inside = np.einsum("ij,ij->i", g, g) < size[0] ** 2
    elif kind == 4:  # gradient of the scaled implicit function (exact on the surface)
        g = w / size ** 2
        inside = np.einsum("ij,ij->i", w / size, w / size) < 1.0
    elif kind in (5, 6):
        half = size[:3].copy() if kind == 6 else np.array([size[0], size[0], size[1]])
        if kind == 6:
            closest = np.clip(w, -half, half)
            g = w - closest
            inside = np.all(np.abs(w) < half, axis=1)
        else:
            rho = np.hypot(w[:, 0], w[:, 1])
            scale = np.where(rho > size[0], size[0] / np.maximum(rho, TINY), 1.0)
            closest = np.c_[w[:, 0] * scale, w[:, 1] * scale, np.clip(w[:, 2], -size[1], size[1])]
            g = w - closest
            inside = (rho < size[0]) & (np.abs(w[:, 2]) < size[1])
    else:
        raise ValueError(f"geom type {kind} is not supported for organ contact")
    norm = np.linalg.norm(g, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = (g / norm) @ R.T
    out[inside | (norm[:, 0] < TINY)] = np.nan
    return out
