"""Held regions: where an organ is attached (ligaments, a support), as geometric rules.

A rule is a list of regions (their union); :func:`held_points` evaluates it on surface points
with their outward normals, :func:`fixed_vertices` on a mesh's vertices, both as the sign of the
rule's signed level set (:func:`level_set`, which the conforming meshes of
:mod:`mjbem.surfaces.conform` follow).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

__all__ = ["fixed_vertices", "held_points", "level_set", "voxel_distance", "label_rule",
           "rim_voxels", "REGION_KINDS", "check_rule", "LABEL_SMOOTHING"]


def fixed_vertices(vertices, faces, rule) -> np.ndarray:
    """Evaluate a geometric fixed-region rule on a mesh's vertices.

    Parameters
    ----------
    vertices : (n, 3) float
        Mesh vertices (m) in the organ frame.
    faces : (f, 3) int
        Outward triangles (for the vertex normals: area-weighted face normals).
    rule : list of dict
        See :func:`held_points`.

    Returns
    -------
    (n,) bool
        True on held vertices.
    """
    from mjbem.surfaces.quality import vertex_normals

    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    return held_points(v, vertex_normals(v, f), rule)


def held_points(points, normals, rule) -> np.ndarray:
    """Evaluate a geometric fixed-region rule on surface points with their outward normals.

    Parameters
    ----------
    points : (m, 3) float
        Surface points (m) in the organ frame.
    normals : (m, 3) float
        Their outward unit normals (used by regions with a ``normal`` condition).
    rule : list of dict
        Union of regions. Each region has a ``kind`` and its parameters (m):

        - ``"ball"``: ``centre`` (3,), ``radius``: ``|x - centre| < radius``;
        - ``"slab"``: ``point``, ``direction``, ``half_width``: ``|(x - point) . d| < half_width``;
        - ``"halfspace"``: ``point``, ``direction``: ``(x - point) . d > 0``;
        - ``"box"``: ``centre``, ``half_extents`` (3,), optional ``axes`` (3, 3) whose rows are
          the box's axes (default x, y, z): ``|(x - centre) . a_i| < h_i`` for every axis;
        - ``"intersection"``: ``regions``, a list of regions (any kind, with their own normal
          conditions): the points in all of them;
        - ``"grid"``: ``values`` (n0, n1, n2), a level set sampled at voxel centres (m),
          ``origin``, ``spacing`` (3,) and ``direction`` (3, 3) or None of the grid (as
          :func:`voxel_distance`): where its trilinear interpolation is negative (a held label's
          region, :func:`label_rule`; points off the grid are not held);
        - ``"all"``: every point;

        and optionally ``normal`` (3,) with ``min_cos``: only points whose outward unit normal
        ``n`` has ``n . normal / |normal| > min_cos``. Other keys (``name``) are ignored.

    Returns
    -------
    (m,) bool
        True on held points.
    """
    return level_set(points, normals, rule) < 0.0


def level_set(points, normals, rule, normal_scale: float = 1.0) -> np.ndarray:
    """Signed level set of a held-region rule: negative inside (held), positive outside.

    Parameters
    ----------
    points : (m, 3) float
        Surface points (m).
    normals : (m, 3) float
        Their outward unit normals.
    rule : list of dict
        As :func:`held_points` (union of regions, each optionally with a ``normal``
        and ``min_cos``).
    normal_scale : float
        Length (m) that multiplies a normal condition's ``min_cos - n . N`` (only the sign, and
        so the boundary, is independent of it).

    Returns
    -------
    (m,) float
        ``phi`` (m); ``phi < 0`` exactly where :func:`held_points` is True.
    """
    v = np.asarray(points, dtype=float)
    n = np.asarray(normals, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or n.shape != v.shape:
        raise ValueError(f"points and normals must both be (m, 3); got {v.shape} and {n.shape}")
    if isinstance(rule, dict) or not len(rule):
        raise ValueError(f"a held-region rule is a non-empty list of regions (dicts); got {rule!r}")
    phi = np.full(len(v), np.inf)
    for region in rule:
        phi = np.minimum(phi, _region_level_set(v, n, region, normal_scale))
    return phi


def check_rule(rule) -> list:
    """A held-region rule checked before use: a non-empty list of regions (dicts with a known
    ``kind`` and their parameters); returned as given.

    Raises
    ------
    ValueError
        Not a list of dicts, an unknown kind, a missing or malformed parameter (with what was
        expected).
    """
    if not isinstance(rule, list) or not rule or not all(isinstance(r, dict) and "kind" in r for r in rule):
        raise ValueError("the held rule must be a non-empty list of regions, each a JSON "
                         f"object with a \"kind\" (one of {', '.join(REGION_KINDS)}); got {rule!r}")
    try:   # every region's parameters, on one point
        level_set(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), rule)
    except KeyError as exc:
        raise ValueError(f"a region of the held rule lacks {exc.args[0]!r} (see "
                         "mjbem.surfaces.held.held_points)") from None
    except (TypeError, IndexError, ValueError) as exc:
        if str(exc).startswith(("unknown", "a box", "an intersection")):
            raise
        raise ValueError(f"the held rule has a bad parameter ({exc}): centre, point, direction and normal "
                         "are 3 numbers, radius, half_width and min_cos one (see "
                         "mjbem.surfaces.held.held_points)") from None
    return rule


#: Region kinds of a held-region rule (:func:`held_points`).
REGION_KINDS = ("ball", "slab", "halfspace", "box", "intersection", "grid", "all")


def _region_level_set(v, n, region, normal_scale):
    """One region's signed level set (m): its geometry's, then its normal condition's."""
    kind = region.get("kind") if isinstance(region, dict) else None
    if kind == "ball":
        g = np.linalg.norm(v - np.asarray(region["centre"], dtype=float), axis=1) - region["radius"]
    elif kind in ("slab", "halfspace"):
        d = np.asarray(region["direction"], dtype=float)
        s = (v - np.asarray(region["point"], dtype=float)) @ (d / np.linalg.norm(d))
        g = np.abs(s) - region["half_width"] if kind == "slab" else -s
    elif kind == "box":
        axes = np.asarray(region.get("axes", np.eye(3)), dtype=float)
        half = np.asarray(region["half_extents"], dtype=float)
        if axes.shape != (3, 3) or half.shape != (3,) or not np.all(half > 0):
            raise ValueError(f"a box needs axes (3, 3) and half_extents (3,) > 0; got {region!r}")
        local = (v - np.asarray(region["centre"], dtype=float)) @ (
            axes / np.linalg.norm(axes, axis=1, keepdims=True)).T
        g = np.max(np.abs(local) - half, axis=1)
    elif kind == "intersection":
        parts = region.get("regions")
        if not parts:
            raise ValueError(f"an intersection needs a non-empty list of regions; got {region!r}")
        g = np.max([_region_level_set(v, n, part, normal_scale) for part in parts], axis=0)
    elif kind == "grid":
        g = _grid_level_set(v, region)
    elif kind == "all":
        g = np.full(len(v), -np.inf)
    else:
        raise ValueError(f"unknown fixed-region kind {kind!r}; expected one of {REGION_KINDS}")
    if "normal" in region:
        axis = np.asarray(region["normal"], dtype=float)
        c = n @ (axis / np.linalg.norm(axis))
        g = np.maximum(g, normal_scale * (float(region.get("min_cos", 0.0)) - c))
    return g


# --------------------------------------------------------------------------------------------
# a held region given as a label of the segmentation (the surface that touches it)
# --------------------------------------------------------------------------------------------

#: Face neighbours in a voxel grid.
_FACE_NEIGHBOURS = ndimage.generate_binary_structure(3, 1)


def rim_voxels(mask) -> np.ndarray:
    """Voxel indices (k, 3) of ``mask`` with a face neighbour outside it: the only voxels that can
    be nearest to a point outside the label."""
    mask = np.asarray(mask, dtype=bool)
    return np.argwhere(mask & ~ndimage.binary_erosion(mask, structure=_FACE_NEIGHBOURS, border_value=0))


def _to_index(points, spacing, origin, direction) -> np.ndarray:
    """Continuous voxel indices of points (the inverse of ``origin + direction @ (ijk * spacing)``)."""
    rot = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    offset = np.asarray(points, dtype=float) - np.asarray(origin, dtype=float)
    return (offset @ rot) / np.asarray(spacing, dtype=float)


def voxel_distance(points, held_mask, spacing, origin, direction) -> np.ndarray:
    """Distance of points to the nearest voxel centre of a label, in voxels (measured in voxel
    index space: one voxel along each axis whatever its size in metres).

    Parameters
    ----------
    points : (m, 3) float
        Points (m) in the grid's frame.
    held_mask : (n0, n1, n2) bool
        The label's voxels (``volume.npz``'s ``held_bits``).
    spacing, origin : (3,) float
        The grid's voxel size and the centre of voxel ``(0, 0, 0)`` (m).
    direction : (3, 3) float or None
        Directions of the array axes (columns); None: the identity.

    Returns
    -------
    (m,) float
        ``inf`` where the label has no voxel.
    """
    rim = rim_voxels(held_mask)
    ijk = _to_index(points, spacing, origin, direction)
    if len(rim) == 0:
        return np.full(len(ijk), np.inf)
    return cKDTree(rim.astype(float)).query(ijk)[0]


#: Gaussian smoothing (voxels) of a held label's distance field in :func:`label_rule`: the
#: distance to the label's voxel centres is a union of balls around them, scalloped at the
#: voxel scale, which a Gaussian of half a voxel damps to 0.7 % (exp(-2 pi^2 sigma^2)). More
#: erodes the thin wedge a support leaves along the organ (the tests' blob: 0.5 voxel moved
#: 8 of its 492 held fine vertices, 0.7 voxel 17, 1 voxel 71).
LABEL_SMOOTHING = 0.5


def label_rule(held_mask, spacing, origin, direction, distance_voxels,
               smoothing: float = LABEL_SMOOTHING, name: str = "held label") -> list:
    """A held label's region as a rule with a smooth boundary (a ``"grid"`` region): where the
    distance to the label's voxel centres (:func:`voxel_distance`'s, in voxels), smoothed by a
    Gaussian of ``smoothing`` voxels, is below ``distance_voxels``. Unlike that distance
    unsmoothed (:func:`voxel_distance` against ``distance_voxels``) its level set is one smooth
    curve on an organ's surface, which a coarse mesh conforms to
    (:func:`mjbem.surfaces.conform.conforming_mesh`, the singular clamp edge along it).

    Parameters
    ----------
    held_mask : (n0, n1, n2) bool
        The label's voxels.
    spacing, origin, direction
        The grid (:func:`voxel_distance`).
    distance_voxels : float
        Held distance (voxels, > 0).
    smoothing : float
        Gaussian sigma (voxels, >= 0).

    Returns
    -------
    list of dict
        A rule of one ``"grid"`` region (level set in m: voxels times the mean spacing).
    """
    mask = np.asarray(held_mask, dtype=bool)
    if mask.ndim != 3 or not mask.any():
        raise ValueError(f"held_mask must be a 3-d boolean grid with at least one voxel; got "
                         f"shape {mask.shape} with {int(mask.sum())} voxels")
    if not (np.isfinite(distance_voxels) and distance_voxels > 0):
        raise ValueError(f"distance_voxels must be a positive number, got {distance_voxels}")
    if not (np.isfinite(smoothing) and smoothing >= 0):
        raise ValueError(f"smoothing must be a non-negative number (voxels), got {smoothing}")
    # the distance to the label's voxel centres is signed distance to its voxel surface + 1/2
    # outside (half a voxel from the centres); the signed one has no kink at the label's
    # surface, so the Gaussian moves its level sets by the curvature alone (the unsigned one,
    # smoothed, put the boundary 0.5 voxel nearer the label than the raw distance)
    signed = np.where(mask, 0.5 - ndimage.distance_transform_edt(mask),
                      ndimage.distance_transform_edt(~mask) - 0.5)
    if smoothing > 0:
        signed = ndimage.gaussian_filter(signed, float(smoothing), mode="nearest")
    scale = float(np.mean(np.asarray(spacing, dtype=float)))
    return [{"kind": "grid", "values": (signed + 0.5 - float(distance_voxels)) * scale,
             "origin": np.asarray(origin, dtype=float), "spacing": np.asarray(spacing, dtype=float),
             "direction": None if direction is None else np.asarray(direction, dtype=float),
             "name": name}]


def _grid_level_set(v, region) -> np.ndarray:
    """A ``"grid"`` region's level set at points ``v`` (m): trilinear, +inf off the grid."""
    values = np.asarray(region["values"], dtype=float)
    if values.ndim != 3:
        raise ValueError(f"a grid region's values must be a 3-d array; got shape {values.shape}")
    ijk = _to_index(v, region["spacing"], region["origin"], region.get("direction"))
    g = ndimage.map_coordinates(values, ijk.T, order=1, mode="nearest")
    off = np.any((ijk < -0.5) | (ijk > np.asarray(values.shape) - 0.5), axis=1)
    g[off] = np.inf
    return g
