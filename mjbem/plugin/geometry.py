"""The instruments' contact geometry: MuJoCo primitive geoms met by lines along the organ's points.

A contact point ``p`` pushed along a unit direction ``m`` meets an instrument geom where the line
``p + s m`` is inside it, over one interval ``lo <= s <= hi`` (the geoms are convex):
:func:`line_interval`. The direction of a new contact is minus the geom's outward normal at the
point of the geom closest to the point: :func:`outward_normal`. Both are the compiled kernels of
:mod:`mjbem.plugin.kernels` (the ones the step uses), here with a NumPy-array interface; their
NumPy reference is ``tests/plugin_reference.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["SUPPORTED_GEOMS", "line_interval", "outward_normal", "half_extents",
           "check_contact_geom"]

#: MuJoCo geom types an instrument's contact geometry may use (mjtGeom values).
SUPPORTED_GEOMS = {2: "sphere", 3: "capsule", 4: "ellipsoid", 5: "cylinder", 6: "box"}


def _kind(kind) -> int:
    kind = int(kind)
    if kind not in SUPPORTED_GEOMS:
        raise ValueError(f"geom type {kind} is not supported for organ contact; use one of "
                         f"{sorted(SUPPORTED_GEOMS.values())}")
    return kind


def _frame(size, pos, mat):
    return (np.ascontiguousarray(size, dtype=float).reshape(-1)[:3],
            np.ascontiguousarray(pos, dtype=float).reshape(3),
            np.ascontiguousarray(mat, dtype=float).reshape(3, 3))


def line_interval(kind: int, size, pos, mat, points, directions):
    """Where the lines ``points + s directions`` are inside a MuJoCo primitive geom.

    Parameters
    ----------
    kind : int
        MuJoCo geom type (``mjtGeom``): sphere 2, capsule 3, ellipsoid 4, cylinder 5, box 6.
    size : (3,) float
        The geom's ``size`` as MuJoCo stores it (radius / half-lengths, m).
    pos : (3,) float
        Geom centre (m), world.
    mat : (9,) or (3, 3) float
        Geom orientation (rows of the world-from-geom rotation, as ``data.geom_xmat``).
    points : (m, 3) float
        Line origins (m), world.
    directions : (m, 3) float
        Unit directions, world.

    Returns
    -------
    lo, hi : (m,) float
        The line is inside the geom for ``lo <= s <= hi`` (m along the direction); NaN where it
        misses. The geoms are convex, so that is one interval.
    """
    from mjbem.plugin import kernels

    kind = _kind(kind)
    size, pos, R = _frame(size, pos, mat)
    points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
    directions = np.ascontiguousarray(directions, dtype=float).reshape(-1, 3)
    lo, hi = np.empty(len(points)), np.empty(len(points))
    kernels.interval(kind, size, pos, R, points, directions, lo, hi)
    return lo, hi


def outward_normal(kind: int, size, pos, mat, points):
    """Outward unit normal of a primitive geom at the surface point closest to each point.

    Parameters
    ----------
    kind, size, pos, mat
        As :func:`line_interval`.
    points : (m, 3) float
        Query points (m), world.

    Returns
    -------
    normals : (m, 3) float
        World frame; NaN rows for points inside the geom (no unique closest exterior point).
    """
    from mjbem.plugin import kernels

    kind = _kind(kind)
    size, pos, R = _frame(size, pos, mat)
    points = np.ascontiguousarray(points, dtype=float).reshape(-1, 3)
    out = np.empty((len(points), 3))
    kernels.normal(kind, size, pos, R, points, out)
    return out


def half_extents(kind: int, size) -> np.ndarray:
    """Half extents (m) of a primitive geom's bounding box in its own frame."""
    if kind == 2:
        return np.full(3, size[0])
    if kind == 3:
        return np.array([size[0], size[0], size[1] + size[0]])
    if kind == 5:
        return np.array([size[0], size[0], size[1]])
    return np.asarray(size[:3], dtype=float)


def check_contact_geom(name: str, kind: int, instrument: str = "") -> None:
    """ValueError naming a geom (and its instrument) whose type the organ contact cannot handle
    (a mesh, a plane, a height field, an SDF: only primitive geoms have the closed-form line
    intervals the contact solves on)."""
    import mujoco

    kind = int(kind)
    if kind in SUPPORTED_GEOMS:
        return
    try:
        type_name = mujoco.mjtGeom(kind).name.removeprefix("mjGEOM_").lower()
    except ValueError:
        type_name = "geom"
    owner = f"instrument {instrument!r}: " if instrument else ""
    raise ValueError(f"{owner}contact geom {name!r} is a {type_name} (mjtGeom {kind}); organ "
                     f"contact supports {', '.join(SUPPORTED_GEOMS.values())} geoms (use one, or "
                     f"give the geom contype=0 conaffinity=0 to keep it out of all contacts)")
