"""Segmentation volumes in: NIfTI and DICOM label maps (:func:`read_volume`), the organ's
voxels (checked, largest component, cavities filled), marching cubes and Taubin smoothing, and
the anti-aliased surface of a binary segmentation (:func:`smooth_surface`).

:func:`mjbem.surfaces.from_volume` chains these into the fine render mesh.

Smooth surfaces from a binary mask
----------------------------------
A segmentation only says, voxel centre by voxel centre, inside or outside; its marching-cubes
surface (level 0.5 of the indicator: every vertex at the midpoint of a grid edge between an
inside and an outside centre) is a staircase, and a few Taubin passes (``smooth="taubin"``, what
the shipped models were built with) round the steps into lumps but do not remove them: Taubin's
low-pass keeps wavelengths of more than about ten edges, and the terraces on a surface nearly
parallel to a voxel plane are wider than that. ``smooth="antialias"`` (:func:`smooth_surface`):

1. **Anti-aliased indicator.** The 0/1 mask is filtered with a "twiced" Gaussian
   ``2 G - G G`` (:func:`twiced_gaussian`; transfer ``1 - (1 - g)^2``: flat to second order at
   zero frequency, so a plain Gaussian's shrinkage of convex parts, about ``sigma^2 / R``, is
   cancelled to the next order) with ``sigma`` = :data:`ANTIALIAS_SIGMA` x the largest voxel size,
   isotropic in metres (anisotropic voxels are smoothed more along their fine axes). The
   filtered field is then held on its voxel centre's side of 0.5 (by :data:`CENTRE_MARGIN`;
   the sign constraint of Whitaker and Lempitsky, applied once) and iso-surfaced at 0.5 by
   marching cubes: the surface separates the inside from the outside centres, so it has the
   segmentation's topology, keeps parts thinner than the filter (a 2-voxel plate or rod,
   which a filter alone erases) and puts every vertex on a grid edge between an inside and
   an outside centre.
2. **Band-constrained Taubin.** Taubin lambda/mu pairs (non-shrinking low-pass, which also evens
   out marching cubes' slivers), each followed by a projection onto the band ``|d| <=``
   :data:`BAND_VOXELS` around the segmentation boundary, where ``d`` is the boundary distance
   in voxels (:class:`BoundaryDistance`: at each voxel centre the distance in voxels to the
   nearest centre of the other kind, minus half a voxel, trilinearly interpolated; exactly 0 at the midpoints where the
   binary marching cubes put its vertices); a vertex outside the band is moved along ``grad d``
   back to its edge.
3. **Volume correction.** A uniform offset along the vertex normals, ``(V_voxels - V) / area``,
   then the band projection again (three rounds): the enclosed volume equals the voxel count
   times the voxel volume to about 1e-5.
4. **Guard.** The interpolated distance is not exact near the staircase's corners (up to 0.15
   voxel under), so the exact distance to the binary marching-cubes surface is checked last and
   any vertex farther than :data:`GUARD_VOXELS` is pulled straight towards it: every vertex is
   within half a voxel, by construction (on the test shapes and organs none is moved).

Measured (``tests/test_smoothing.py``; roughness = area-weighted RMS angle between the face
normals and the analytic surface's normals; distance = exact closest-point distance to the
binary marching-cubes surface, in voxels of index space; ``smoothing_iterations=30``):

===============================  =========  =========  ===================  ==========
case                             volume     max dist.  roughness (deg)      analytic
                                 error      (voxels)   taubin -> antialias  surface
===============================  =========  =========  ===================  ==========
sphere R 30 mm, 1.5 mm voxels    < 1e-5     0.43       5.1 -> 2.0           0.5
ellipsoid 40 x 25 x 18 mm,       < 1e-5     0.45       9.1 -> 3.5           1.1
1 x 1.5 x 2 mm voxels
shipped liver, 2 x 2.5 x 2 mm    < 1e-5     0.45       5.7 -> 2.0           0.6
shipped kidney, 1 x 1.25 x 1 mm  < 1e-5     0.46       5.4 -> 3.0           0.8
===============================  =========  =========  ===================  ==========

(``"taubin"``'s volume errors are 0.07-0.2 %. The last column is the analytic surface itself,
meshed like the others: the floor of the measure; it lies up to 0.46-0.50 voxel from the
staircase. The kidney's broad anterior face lies almost in a voxel plane, and faint wide
terraces are left there: 100 iterations take it to 2.6.) Every boundary point is also within
0.53-0.62 voxel of the smooth surface (the other direction). The liver's fine surface takes
about 0.8 s against 0.1 s for ``"taubin"`` (one core; the coarse remesh that follows, ~2.7 s,
is unchanged).

Tried and measured worse: a plain Gaussian (shrinks: -0.9 % volume at 1 voxel, -1.8 % at
1.5 on the sphere, and keeps more terracing), a wider filter (3-4 x the largest voxel: more of
the shape's own curvature is lost, the band binds and leaves creases: ellipsoid 4.3-5.3
degrees), sign-constrained smoothing of the distance field on the grid (converges onto the
inside voxel centres, the staircase again), implicit bilaplacian fairing in the band (10-25 %
smoother, but 3-5 x slower and past half a voxel on the kidney). Related: Whitaker (1999),
"Reducing aliasing artifacts in iso-surfaces of binary volumes"; Lempitsky (2010), "Surface
extraction from binary volumes with higher-order smoothness" (smoothness subject to the
voxel-centre sign constraints, on the grid).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.csgraph import connected_components

from mjbem._optional import require
from mjbem.surfaces.meshcheck import signed_volume
from mjbem.surfaces.quality import face_normals, vertex_normals
from mjbem.surfaces.repair import compact

__all__ = ["Volume", "read_volume", "prepare_volume", "largest_component_filled", "marching_cubes",
           "taubin_smooth", "smooth_surface", "twiced_gaussian", "BoundaryDistance", "band_smooth",
           "SMOOTHING_METHODS", "DEFAULT_SMOOTHING_ITERATIONS", "ANTIALIAS_SIGMA", "BAND_VOXELS",
           "CENTRE_MARGIN", "GUARD_VOXELS", "MAX_VOXEL_SIZE"]

TAUBIN_LAMBDA = 0.5
TAUBIN_MU = -0.53
DEFAULT_SMOOTHING_ITERATIONS = 30

#: Fine-surface methods of :func:`smooth_surface` (``from_volume(smooth=...)``).
SMOOTHING_METHODS = ("antialias", "taubin", "none")

#: Width of the anti-aliasing filter of ``smooth="antialias"``: sigma = this x the largest voxel size.
ANTIALIAS_SIGMA = 2.0

#: The anti-aliased surface is kept within this many voxels of the segmentation boundary (the
#: target is half a voxel; the margin covers the interpolated distance's error, measured <= 0.05).
BAND_VOXELS = 0.45

#: The anti-aliased indicator is held at >= 0.5 + this at inside voxel centres and <= 0.5 - this
#: at outside ones (about 0.05 voxel at the filter's slope): the surface separates them.
CENTRE_MARGIN = 0.01

#: Hard limit (voxels) on the exact distance from a fine vertex to the segmentation boundary,
#: enforced last (:func:`_hold_near_boundary`): the interpolated distance of the band is up to
#: 0.15-0.2 voxel off the exact one near the staircase's corners.
GUARD_VOXELS = 0.49

#: Rounds of the final volume correction (offset along the normals, then the band projection).
VOLUME_ROUNDS = 3

#: Voxels of padding around the mask before filtering (the filter's support is ~ 3 sigma).
_SMOOTH_PAD = 8

#: A voxel larger than this (m) is taken for a unit mistake (millimetres given as metres).
MAX_VOXEL_SIZE = 0.05

#: ``direction`` must be orthonormal to this tolerance (``|D^T D - I|``).
DIRECTION_ATOL = 1e-6

_CONNECTIVITY_6 = ndimage.generate_binary_structure(3, 1)

#: NIfTI spatial units to metres; "unknown" is read as millimetres (the NIfTI convention).
_NIFTI_UNITS = {"meter": 1.0, "mm": 1e-3, "micron": 1e-6, "unknown": 1e-3}
_MM = 1e-3
#: DICOM slices must be evenly spaced within this fraction of the median spacing.
SLICE_SPACING_RTOL = 0.01


@dataclass(frozen=True, eq=False)
class Volume:
    """A voxel volume with its geometry, as read by :func:`read_volume`.

    Attributes
    ----------
    data : (n0, n1, n2) int or bool array
        Labels (or a mask) in the file's own axis order.
    spacing : (3,) float
        Voxel size along the three array axes (m).
    origin : (3,) float
        World position of the centre of voxel ``(0, 0, 0)`` (m).
    direction : (3, 3) float
        Orthonormal; column ``a`` is the world direction of array axis ``a``.
    """

    data: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray


# --------------------------------------------------------------------------------------------
# checked voxels
# --------------------------------------------------------------------------------------------


def prepare_volume(mask, spacing, label, axes, origin, direction=None):
    """Checked boolean volume, spacing (3,), origin (3,) in metres and direction (3, 3)."""
    arr = np.asarray(mask)
    if arr.ndim != 3:
        raise ValueError(f"mask must be a 3-D voxel array; got shape {arr.shape}")
    if arr.dtype == np.bool_:
        if label is not None:
            raise ValueError("label is only meaningful for an integer (labelled) volume; the mask is boolean")
        solid = arr
    elif np.issubdtype(arr.dtype, np.integer):
        if label is None:
            labels = np.unique(arr)
            labels = labels[labels != 0]
            if labels.size > 1:
                raise ValueError(
                    f"the volume holds {labels.size} labels {labels[:8].tolist()}: pass label= to pick the organ"
                )
            solid = arr != 0
        else:
            solid = arr == label
    else:
        raise ValueError(f"mask must be boolean or integer-labelled; got dtype {arr.dtype}")
    if not solid.any():
        raise ValueError(
            "the mask is empty" + ("" if label is None else f" for label {label}") + ": no organ voxel"
        )
    try:
        sp_ = np.array(np.broadcast_to(np.asarray(spacing, dtype=float), (3,)))
    except (TypeError, ValueError):
        sp_ = np.asarray(spacing, dtype=object)
    if sp_.shape != (3,) or sp_.dtype == object:
        raise ValueError(f"spacing must be a number or 3 numbers (m per voxel along each axis); got shape {sp_.shape}")
    if not np.isfinite(sp_).all() or (sp_ <= 0).any():
        raise ValueError(f"spacing must be finite and > 0 (m); got {sp_.tolist()}")
    if (sp_ > MAX_VOXEL_SIZE).any():
        raise ValueError(
            f"spacing {sp_.tolist()} is larger than {MAX_VOXEL_SIZE} m per voxel: spacing is in metres "
            "(1.5 mm is 1.5e-3)"
        )
    org = np.asarray(origin, dtype=float)
    if org.shape != (3,) or not np.isfinite(org).all():
        raise ValueError(f"origin must be 3 finite numbers (m); got {origin!r}")
    rot = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    if rot.shape != (3, 3) or not np.isfinite(rot).all() or np.abs(rot.T @ rot - np.eye(3)).max() > DIRECTION_ATOL:
        raise ValueError(
            "direction must be an orthonormal 3 x 3 matrix (columns: world directions of the array "
            f"axes); got {direction!r}"
        )
    if axes == "zyx":
        solid = solid.transpose(2, 1, 0)
        sp_ = sp_[::-1]
        rot = np.eye(3) if direction is None else rot[:, ::-1]
    elif axes != "xyz":
        raise ValueError(f"axes must be 'xyz' or 'zyx'; got {axes!r}")
    return np.ascontiguousarray(solid, dtype=bool), sp_.copy(), org, rot


def largest_component_filled(solid: np.ndarray) -> np.ndarray:
    """The largest face-connected component of ``solid`` with its internal cavities filled."""
    labels, count = ndimage.label(solid, structure=_CONNECTIVITY_6)
    if count > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        solid = labels == int(np.argmax(sizes))
    return ndimage.binary_fill_holes(solid, structure=_CONNECTIVITY_6)


# --------------------------------------------------------------------------------------------
# volume -> fine mesh
# --------------------------------------------------------------------------------------------


def marching_cubes(solid, spacing, origin, direction=None):
    """Outward-oriented marching-cubes surface of a boolean volume (level 0.5), in metres."""
    return _field_surface(np.pad(solid.astype(np.float32), 1), 0.5, spacing, origin, direction, 1)


def _largest_piece(vertices, faces):
    """Keep the connected piece of a mesh with the most faces (drops stray bits)."""
    n = vertices.shape[0]
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(e.shape[0], dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
    count, labels = connected_components(graph, directed=False)
    if count == 1:
        return vertices, faces
    face_label = labels[faces[:, 0]]
    keep = face_label == np.argmax(np.bincount(face_label))
    return compact(vertices, faces[keep])


def _umbrella(faces, n):
    """Uniform (umbrella) averaging operator: row i averages the neighbours of vertex i."""
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    A = sp.coo_matrix((np.ones(2 * e.shape[0]), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A


def taubin_smooth(vertices, faces, iterations: int = DEFAULT_SMOOTHING_ITERATIONS,
                  lamb: float = TAUBIN_LAMBDA, mu: float = TAUBIN_MU) -> np.ndarray:
    """Taubin lambda/mu smoothing: low-pass filtering that does not shrink the surface.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions (m).
    faces : (f, 3) int
    iterations : int
        Number of (lambda, mu) pairs.
    lamb, mu : float
        Step sizes, ``0 < lamb < -mu``.

    Returns
    -------
    (n, 3) float
        Smoothed positions (m); the topology is unchanged.
    """
    iterations = int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0; got {iterations}")
    v = np.array(vertices, dtype=float)
    if iterations == 0:
        return v
    L = _umbrella(np.asarray(faces), v.shape[0])
    for _ in range(iterations):
        v += lamb * (L @ v - v)
        v += mu * (L @ v - v)
    return v


def _field_surface(field, level, spacing, origin, direction, pad):
    """Outward marching-cubes surface (m) of ``field`` (padded by ``pad`` voxels), largest piece."""
    measure = require("skimage.measure", "image")
    vertices, faces, _, _ = measure.marching_cubes(np.asarray(field, dtype=np.float32), level=level,
                                                   spacing=tuple(spacing), allow_degenerate=False)
    vertices = vertices.astype(np.float64) - pad * np.asarray(spacing)
    if direction is not None:
        vertices = vertices @ np.asarray(direction).T
    vertices += origin
    faces = faces.astype(np.int64)
    if signed_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    return _largest_piece(vertices, faces)


def twiced_gaussian(field, sigma):
    """``2 G f - G G f`` for the Gaussian filter ``G`` of width ``sigma`` (voxels, scalar or per
    axis): a low-pass whose transfer ``1 - (1 - g)^2`` is flat to second order at zero frequency,
    so that the iso-surfaces of a smooth field do not move to first order in ``sigma^2``."""
    once = ndimage.gaussian_filter(np.asarray(field, dtype=np.float32), sigma)
    return 2.0 * once - ndimage.gaussian_filter(once, sigma)


class BoundaryDistance:
    """Signed distance (voxels, > 0 outside) to a mask's boundary, the surface between its inside
    and outside voxel centres, trilinearly interpolated at world points.

    At voxel centres it is the Euclidean distance (in voxels of index space) to the nearest
    centre of the other kind (the distance transform, computed within :attr:`RADIUS`), minus
    half a voxel: +-0.5 next to the boundary, 0 half-way between an inside and an outside
    centre (where the binary marching cubes puts its vertices). Between centres it is
    interpolated: within the band ``|d| <= 0.5`` it is within 0.15 voxel (under) to 0.2 voxel
    (over) of the exact distance to the binary marching-cubes surface (measured on the test
    shapes and organs), the error largest at the staircase's corners.

    Parameters
    ----------
    solid : (n0, n1, n2) bool
    spacing, origin : (3,) float
        Voxel size and the world position of voxel ``(0, 0, 0)``'s centre (m).
    direction : (3, 3) float, optional
        World directions of the array axes (columns); default the identity.
    """

    #: Distances are exact up to this many voxels (the nearest centre of the other kind among
    #: the offsets within it, which is the distance transform there); farther centres get
    #: sqrt(RADIUS^2 + 1), the next possible value: only the band ``|d| <= 0.5`` is ever used,
    #: whose cells' corners lie within 1.5 voxels.
    RADIUS = 2
    PAD = RADIUS

    def __init__(self, solid, spacing, origin, direction=None):
        padded = np.pad(np.asarray(solid, dtype=bool), self.PAD)
        r = self.RADIUS
        steps = np.arange(-r, r + 1)
        offsets = [(a, b, c) for a in steps for b in steps for c in steps if 0 < a * a + b * b + c * c <= r * r]
        nearest = np.full(padded.shape, np.sqrt(r * r + 1.0))
        for offset in sorted(offsets, key=lambda o: -np.dot(o, o)):  # nearest last: it wins
            # np.roll wraps around, onto the outside padding (at least RADIUS voxels): harmless
            nearest[np.roll(padded, offset, axis=(0, 1, 2)) != padded] = np.sqrt(np.dot(offset, offset))
        self.distance = np.where(padded, 0.5 - nearest, nearest - 0.5)
        self.gradient = np.gradient(self.distance)
        self.spacing = np.asarray(spacing, dtype=float)
        self.origin = np.asarray(origin, dtype=float)
        self.direction = np.eye(3) if direction is None else np.asarray(direction, dtype=float)

    def _index(self, points):
        return (np.asarray(points, dtype=float) - self.origin) @ self.direction / self.spacing + self.PAD

    def _world(self, index):
        return ((index - self.PAD) * self.spacing) @ self.direction.T + self.origin

    def __call__(self, points) -> np.ndarray:
        """Signed distance (voxels) at world points (p, 3)."""
        return ndimage.map_coordinates(self.distance, self._index(points).T, order=1, mode="nearest")

    def clamp(self, points, band: float = BAND_VOXELS) -> np.ndarray:
        """The points, those farther than ``band`` voxels from the boundary moved back along the
        distance's gradient to ``band`` (one Newton step on the interpolated distance)."""
        q = self._index(points)
        d = ndimage.map_coordinates(self.distance, q.T, order=1, mode="nearest")
        excess = d - np.clip(d, -band, band)
        out = np.nonzero(excess)[0]
        if out.size == 0:
            return np.array(points, dtype=float)
        g = np.stack([ndimage.map_coordinates(c, q[out].T, order=1, mode="nearest") for c in self.gradient],
                     axis=1)
        q[out] -= (excess[out] / np.maximum((g * g).sum(axis=1), 1e-6))[:, None] * g
        return self._world(q)


def band_smooth(vertices, faces, boundary: BoundaryDistance, iterations: int = DEFAULT_SMOOTHING_ITERATIONS,
                band: float = BAND_VOXELS, volume: float | None = None,
                lamb: float = TAUBIN_LAMBDA, mu: float = TAUBIN_MU) -> np.ndarray:
    """Taubin smoothing kept within ``band`` voxels of a segmentation's boundary, then (with
    ``volume``) the enclosed volume set to ``volume`` (m^3) by offsets along the normals.

    Parameters
    ----------
    vertices : (n, 3) float
        Vertex positions (m).
    faces : (f, 3) int
        Outward triangles.
    boundary : BoundaryDistance
    iterations : int
        (lambda, mu) pairs, each followed by the band projection.
    band : float
        Half-width of the allowed band (voxels).
    volume : float, optional
        Target enclosed volume (m^3): :data:`VOLUME_ROUNDS` rounds of a uniform normal offset
        ``(volume - V) / area`` and the band projection.
    lamb, mu : float
        Taubin step sizes.

    Returns
    -------
    (n, 3) float
        The positions (m); the topology is unchanged.
    """
    iterations = int(iterations)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0; got {iterations}")
    faces = np.asarray(faces)
    v = boundary.clamp(vertices, band)
    L = _umbrella(faces, v.shape[0])
    for _ in range(iterations):
        v += lamb * (L @ v - v)
        v += mu * (L @ v - v)
        v = boundary.clamp(v, band)
    if volume is not None:
        for _ in range(VOLUME_ROUNDS):
            _, area = face_normals(v, faces)
            v = v + (float(volume) - signed_volume(v, faces)) / area.sum() * vertex_normals(v, faces)
            v = boundary.clamp(v, band)
    return v


def _hold_near_boundary(vertices, solid, spacing, origin, direction, limit: float = GUARD_VOXELS):
    """The vertices, those farther than ``limit`` voxels (exact distance in index space) from the
    binary marching-cubes surface pulled straight towards it to ``limit``.

    The nearest of the staircase's vertices, edge midpoints and face centroids (a k-d tree)
    bounds the distance from above; only the vertices it does not clear get the exact query."""
    from scipy.spatial import cKDTree

    from mjbem.surfaces.projector import Projector

    sv, sf = marching_cubes(solid, np.ones(3), np.zeros(3))
    rot = np.eye(3) if direction is None else np.asarray(direction, dtype=float)
    q = (np.asarray(vertices, dtype=float) - origin) @ rot / spacing
    corners = sv[sf]
    samples = np.vstack([sv, corners.mean(axis=1), 0.5 * (corners + np.roll(corners, 1, axis=1)).reshape(-1, 3)])
    bound, _ = cKDTree(samples).query(q)
    out = np.array(vertices, dtype=float)
    check = np.nonzero(bound > limit)[0]
    if check.size == 0:
        return out
    closest, _ = Projector(sv, sf).closest_exact(q[check])
    gap = np.linalg.norm(q[check] - closest, axis=1)
    far = gap > limit
    pulled = closest[far] + (q[check[far]] - closest[far]) * (limit / gap[far])[:, None]
    out[check[far]] = (pulled * spacing) @ rot.T + origin
    return out


def smooth_surface(solid, spacing, origin, direction=None, method: str = "antialias",
                   iterations: int = DEFAULT_SMOOTHING_ITERATIONS,
                   sigma: float = ANTIALIAS_SIGMA) -> tuple[np.ndarray, np.ndarray]:
    """The fine surface (m) of a boolean volume, smoothed by ``method`` (see the module notes).

    Parameters
    ----------
    solid : (n0, n1, n2) bool
        The organ's voxels (one face-connected piece, no cavities:
        :func:`largest_component_filled`).
    spacing, origin : (3,) float
        Voxel size and the world position of voxel ``(0, 0, 0)``'s centre (m).
    direction : (3, 3) float, optional
        World directions of the array axes (columns).
    method : {"antialias", "taubin", "none"}
        ``"antialias"``: twiced-Gaussian anti-aliased indicator, marching cubes at 0.5,
        band-constrained Taubin (``iterations`` pairs) and volume correction: no staircase,
        volume equal to the voxel volume, within :data:`BAND_VOXELS` voxels of the boundary.
        ``"taubin"``: marching cubes of the binary mask and ``iterations`` unconstrained Taubin
        pairs (the shipped models' surfaces; the staircase shows as lumps). ``"none"``: the
        binary marching-cubes staircase.
    iterations : int
        Taubin pairs (>= 0).
    sigma : float
        Filter width of ``"antialias"`` in units of the largest voxel size.

    Returns
    -------
    vertices : (n, 3) float
    faces : (f, 3) int
    """
    if method not in SMOOTHING_METHODS:
        raise ValueError(f"smooth must be one of {SMOOTHING_METHODS}; got {method!r}")
    spacing = np.asarray(spacing, dtype=float)
    if method != "antialias":
        vertices, faces = marching_cubes(solid, spacing, origin, direction)
        if method == "taubin":
            vertices = taubin_smooth(vertices, faces, iterations)
        return vertices, faces
    sigma = float(sigma)
    if not sigma > 0.0:
        raise ValueError(f"sigma must be > 0 (in largest voxel sizes); got {sigma}")
    pad = max(_SMOOTH_PAD, int(np.ceil(4.0 * sigma * spacing.max() / spacing.min())))
    padded = np.pad(np.asarray(solid, dtype=bool), pad)
    field = twiced_gaussian(padded, sigma * spacing.max() / spacing)
    # every voxel centre keeps its side: thin parts survive the filter, the topology is the
    # segmentation's, and each vertex lies on an edge between an inside and an outside centre
    field[padded] = np.maximum(field[padded], 0.5 + CENTRE_MARGIN)
    field[~padded] = np.minimum(field[~padded], 0.5 - CENTRE_MARGIN)
    vertices, faces = _field_surface(field, 0.5, spacing, origin, direction, pad)
    boundary = BoundaryDistance(solid, spacing, origin, direction)
    volume = float(np.count_nonzero(solid) * np.prod(spacing))
    vertices = band_smooth(vertices, faces, boundary, iterations, volume=volume)
    return _hold_near_boundary(vertices, solid, spacing, np.asarray(origin, dtype=float), direction), faces


# --------------------------------------------------------------------------------------------
# medical image files (optional extra "image": nibabel, pydicom)
# --------------------------------------------------------------------------------------------


def read_volume(path) -> Volume:
    """Read a segmentation from a NIfTI file or a DICOM series.

    Parameters
    ----------
    path : str or os.PathLike
        ``.nii`` / ``.nii.gz`` file (nibabel), or a folder holding one DICOM series of a label
        map (pydicom; one file per slice, sorted by ImagePositionPatient).

    Returns
    -------
    Volume
        Labels in the file's axis order with spacing, origin (m, the file's world frame: RAS
        for NIfTI, LPS for DICOM) and direction; pass it to :func:`from_volume`.

    Raises
    ------
    ValueError
        Missing path, non-integer voxel values, inconsistent or unevenly spaced DICOM slices.
    ImportError
        nibabel or pydicom missing (``pip install 'mjbem[image]'``).
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        return _read_dicom_series(path)
    if not os.path.isfile(path):
        raise ValueError(f"no such file or folder: {path!r}")
    if path.endswith((".nii", ".nii.gz")):
        return _read_nifti(path)
    raise ValueError(f"unknown volume format {path!r}: expected .nii, .nii.gz or a DICOM folder")


def _labels(data, source):
    data = np.asarray(data)
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{source}: expected a 3-D volume, got shape {data.shape}")
    if data.dtype == np.bool_ or np.issubdtype(data.dtype, np.integer):
        return data
    if not np.isfinite(data).all() or (data != np.round(data)).any():
        raise ValueError(f"{source}: voxel values are not integer labels (an image, not a segmentation?)")
    return data.astype(np.int32)


def _split_affine(linear):
    spacing = np.linalg.norm(linear, axis=0)
    if (spacing <= 0).any():
        raise ValueError("the volume's affine has a zero-length axis")
    return spacing, linear / spacing


def _read_nifti(path) -> Volume:
    nib = require("nibabel", "image")
    image = nib.load(path)
    unit = _NIFTI_UNITS.get(image.header.get_xyzt_units()[0] or "unknown", _MM)
    affine = np.asarray(image.affine, dtype=float)
    spacing, direction = _split_affine(affine[:3, :3])
    return Volume(_labels(np.asanyarray(image.dataobj), path), spacing * unit, affine[:3, 3] * unit, direction)


def _read_dicom_series(folder) -> Volume:
    pydicom = require("pydicom", "image")
    slices = []
    for name in sorted(os.listdir(folder)):
        file = os.path.join(folder, name)
        if not os.path.isfile(file):
            continue
        try:
            ds = pydicom.dcmread(file)
        except pydicom.errors.InvalidDicomError:
            continue
        if "PixelData" in ds:
            slices.append(ds)
    if not slices:
        raise ValueError(f"no DICOM image slices in {folder!r}")
    first = slices[0]
    orientation = np.asarray(first.ImageOrientationPatient, dtype=float)
    row_dir, col_dir = orientation[:3], orientation[3:]
    normal = np.cross(row_dir, col_dir)
    for ds in slices:
        same = (np.allclose(np.asarray(ds.ImageOrientationPatient, dtype=float), orientation, atol=1e-6)
                and (ds.Rows, ds.Columns) == (first.Rows, first.Columns)
                and np.allclose(np.asarray(ds.PixelSpacing, dtype=float), np.asarray(first.PixelSpacing, dtype=float)))
        if not same:
            raise ValueError(f"{folder!r}: slices differ in orientation, size or pixel spacing (more than one series?)")
    position = np.array([np.asarray(ds.ImagePositionPatient, dtype=float) for ds in slices])
    order = np.argsort(position @ normal, kind="stable")
    along = (position @ normal)[order]
    gaps = np.diff(along)
    if len(slices) < 2 or (gaps <= 0).any():
        raise ValueError(f"{folder!r}: need at least two slices at distinct positions")
    step = float(np.median(gaps))
    if np.abs(gaps - step).max() > SLICE_SPACING_RTOL * step:
        raise ValueError(f"{folder!r}: slices are not evenly spaced (gaps {gaps.min():.4g}-{gaps.max():.4g} mm)")
    data = np.stack([slices[i].pixel_array for i in order])
    row_spacing, col_spacing = (float(x) for x in first.PixelSpacing)  # between rows, between columns
    spacing = np.array([step, row_spacing, col_spacing]) * _MM
    direction = np.column_stack([normal, col_dir, row_dir])  # slice, row index, column index
    return Volume(_labels(data, folder), spacing, position[order[0]] * _MM, direction)
