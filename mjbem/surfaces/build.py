"""An organ's three surfaces (Zhu & Gu 2012, section 2): fine render mesh, coarse physics mesh,
particle surface, and the sparse maps between them.

Two entry points build an :class:`OrganSurfaces` (and :func:`read_volume` reads a segmentation
from a NIfTI file or a DICOM series, optional extra ``image``):

:func:`from_volume` (a segmentation, the paper's pipeline)
    largest connected component, internal cavities filled -> marching cubes (scikit-image) ->
    fine render mesh smoothed without shrinking (Taubin lambda/mu) -> coarse physics mesh at the
    requested vertex count with well-shaped triangles (quadric decimation, then isotropic
    remeshing: split / collapse / valence and angle flips / tangential relaxation, every vertex
    projected back onto the fine surface; then offset along its normals so that it encloses
    the fine mesh's volume) -> particles sampled on the coarse mesh -> maps.

:func:`from_mesh` (a surface mesh the user already has: STL, OBJ, PLY, or a ``trimesh.Trimesh``)
    repaired only where that is safe (duplicate vertices merged, repeated-index and duplicate
    faces dropped, winding made consistent and outward), otherwise rejected with the reason
    (holes with their boundary-edge count, non-manifold edges, several pieces); then the same
    coarse mesh, particles and maps.

Coordinates are metres throughout. Results are deterministic: the same input and arguments give
the same arrays, bit for bit (no unseeded randomness; particle sampling uses ``seed``).

Coarse-mesh quality: on the synthetic liver and kidney of ``models/`` the remesher reaches a
minimum triangle angle of 38-44 degrees at 300-3000 vertices (27 degrees for the kidney at 200
vertices, where the hilum is only a few edges wide); :attr:`MeshQuality.min_angle_deg` reports
it, and a warning is issued below :data:`MIN_ANGLE_TARGET_DEG`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy import ndimage
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import cKDTree

from mjbem._optional import require
from mjbem.surfaces.interp import DEFAULT_NEIGHBOURS, DEFAULT_SUPPORT, barycentric_map, kernel_map
from mjbem.surfaces.meshcheck import check_surface, signed_volume

__all__ = [
    "OrganSurfaces",
    "ParticleSurface",
    "Volume",
    "read_volume",
    "MeshQuality",
    "from_volume",
    "from_mesh",
    "sample_particles",
    "mesh_quality",
    "remesh",
    "taubin_smooth",
    "MIN_ANGLE_TARGET_DEG",
]

# --------------------------------------------------------------------------------------------
# named tolerances and defaults
# --------------------------------------------------------------------------------------------

#: Minimum triangle angle (degrees) the coarse mesh aims above; below it a warning is issued.
MIN_ANGLE_TARGET_DEG = 20.0

#: Default coarse vertex count: the paper's largest model (~1200 vertices).
DEFAULT_COARSE_VERTICES = 1200

#: Fewest coarse vertices accepted (a coarser BEM mesh is not a useful organ).
MIN_COARSE_VERTICES = 20

#: Taubin smoothing of the marching-cubes surface: ``lambda`` (shrink) and ``mu`` (inflate)
#: steps with pass-band ``1/lambda + 1/mu = 0.113`` (Taubin 1995); volume changes < 0.1 %.
TAUBIN_LAMBDA = 0.5
TAUBIN_MU = -0.53
DEFAULT_SMOOTHING_ITERATIONS = 30

#: A voxel larger than this (m) is taken for a unit mistake (millimetres given as metres).
MAX_VOXEL_SIZE = 0.05

#: ``direction`` must be orthonormal to this tolerance (``|D^T D - I|``).
DIRECTION_ATOL = 1e-6

#: Isotropic remeshing (Botsch & Kobbelt 2004): split edges longer than ``4/3 L``, collapse
#: edges shorter than ``4/5 L``, ``L`` the target edge length of the requested vertex count.
SPLIT_RATIO = 4.0 / 3.0
COLLAPSE_RATIO = 4.0 / 5.0
REMESH_ITERATIONS = 10
UNTANGLE_ITERATIONS = 5
RELAX_ITERATIONS = 20
COUNT_ADJUST_ROUNDS = 30

#: A face is folded when its normal is more than FOLD_DEG from the reference surface normal.
FOLD_DEG = 60.0
#: Collapses may turn a neighbouring face's normal by at most this much.
COLLAPSE_MAX_TURN_DEG = 40.0
#: A collapse may not create an angle below this unless it improves on the old faces.
COLLAPSE_MIN_ANGLE_DEG = 15.0
#: Flips only where both the old and new triangle pairs are this close to planar.
FLIP_MAX_DIHEDRAL_DEG = 45.0
#: An angle-improving flip must raise the pair's minimum angle by at least this much.
FLIP_MIN_GAIN_DEG = 0.01
#: Closest-point projection onto the fine surface examines this many nearest fine triangles.
PROJECTION_CANDIDATES = 12

#: Duplicate vertices of a user mesh: closer than ``MERGE_RTOL * bounding-box diagonal``.
MERGE_RTOL = 1e-9
#: A user mesh larger than this (m) is probably in millimetres: a warning suggests ``scale``.
MAX_ORGAN_EXTENT = 2.0

#: Particle sampling: candidates per requested extra particle (farthest-point selection).
PARTICLE_CANDIDATES_PER_POINT = 8

_CONNECTIVITY_6 = ndimage.generate_binary_structure(3, 1)


# --------------------------------------------------------------------------------------------
# result types
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ParticleSurface:
    """Points on the coarse mesh (the paper's particle surface), each tied to a coarse face.

    Attributes
    ----------
    positions : (p, 3) float
        Rest positions (m); ``positions[i] = bary[i] @ coarse.vertices[coarse.faces[face[i]]]``.
    face : (p,) int
        Coarse face of each particle.
    barycentric : (p, 3) float
        Barycentric coordinates in that face (non-negative, rows sum to 1).
    density : float
        The paper's rho: particles per coarse vertex. At 1 the particles are the coarse
        vertices themselves (particle ``i`` is vertex ``i``); above 1 the first ``n_coarse``
        particles are still the vertices, the others are spread evenly over the faces.
    """

    positions: np.ndarray
    face: np.ndarray
    barycentric: np.ndarray
    density: float = 1.0

    def __len__(self) -> int:
        return int(self.positions.shape[0])


@dataclass(frozen=True)
class MeshQuality:
    """Size and triangle quality of a closed triangle mesh.

    Attributes
    ----------
    n_vertices, n_faces : int
    min_angle_deg : float
        Smallest interior triangle angle (degrees; 60 is equilateral).
    angle_p1_deg : float
        1st percentile of the per-triangle minimum angle (degrees).
    max_angle_deg : float
        Largest interior angle (degrees).
    mean_edge, min_edge, max_edge : float
        Edge lengths (m).
    area : float
        Surface area (m^2).
    volume : float
        Enclosed volume (m^3).
    euler : int
        Euler characteristic ``V - E + F`` (2 for a sphere-like surface).
    """

    n_vertices: int
    n_faces: int
    min_angle_deg: float
    angle_p1_deg: float
    max_angle_deg: float
    mean_edge: float
    min_edge: float
    max_edge: float
    area: float
    volume: float
    euler: int


@dataclass(frozen=True, eq=False)
class OrganSurfaces:
    """An organ's fine render mesh, coarse physics mesh, particle surface and the maps between.

    Attributes
    ----------
    fine : trimesh.Trimesh
        Render mesh (m), closed, manifold, outward.
    coarse : trimesh.Trimesh
        Physics (BEM) mesh (m), closed, manifold, outward, well-shaped triangles.
    particles : ParticleSurface
        Particles on the coarse mesh.
    particle_map : (p, n_coarse) scipy.sparse.csr_matrix
        Coarse vertex displacements -> particle displacements (barycentric,
        :func:`mjbem.surfaces.interp.barycentric_map`).
    render_map : (r, p) scipy.sparse.csr_matrix
        Particle displacements -> render vertex displacements (spiky kernel with first-order
        correction, :func:`mjbem.surfaces.interp.kernel_map`; rows sum to 1, rigid motions exact).
    fine_quality, coarse_quality : MeshQuality
    max_deviation : float
        Largest distance (m) from the coarse mesh (vertices and face centroids) to the fine mesh.
    voxel_volume : float or None
        ``count * voxel volume`` (m^3) of the segmentation after component selection and
        filling (:func:`from_volume` only).
    fixed : (n_coarse,) bool or None
        Held coarse vertices, when the surfaces come from an organ model (``mjbem.organ.loader``).
    timings : dict
        Seconds spent per stage (not part of the result's identity).
    """

    fine: trimesh.Trimesh
    coarse: trimesh.Trimesh
    particles: ParticleSurface
    particle_map: sp.csr_matrix
    render_map: sp.csr_matrix
    fine_quality: MeshQuality
    coarse_quality: MeshQuality
    max_deviation: float
    voxel_volume: float | None = None
    fixed: np.ndarray | None = None
    timings: dict = field(default_factory=dict)

    @property
    def min_angle_deg(self) -> float:
        """Smallest triangle angle of the coarse mesh (degrees)."""
        return self.coarse_quality.min_angle_deg

    def render_vertices(self, particle_positions) -> np.ndarray:
        """Render-mesh vertices for given particle positions.

        Parameters
        ----------
        particle_positions : (p, 3) float
            Current particle positions (m).

        Returns
        -------
        (r, 3) float
            ``fine.vertices + render_map @ (particle_positions - particles.positions)`` (m).
        """
        u = np.asarray(particle_positions, dtype=float) - self.particles.positions
        return np.asarray(self.fine.vertices) + self.render_map @ u

    def resample(self, particle_density: float = 1.0, *, seed: int = 0, **kernel) -> "OrganSurfaces":
        """The same meshes with a new particle surface and new maps.

        Parameters
        ----------
        particle_density : float
            rho, >= 1 (see :func:`sample_particles`).
        seed : int
            Seed of the particle sampling.
        **kernel
            ``neighbours``, ``support``, ``order`` of :func:`mjbem.surfaces.interp.kernel_map`.
        """
        particles, pmap, rmap = _particles_and_maps(self.coarse, self.fine, particle_density, seed, kernel)
        return dataclasses.replace(self, particles=particles, particle_map=pmap, render_map=rmap)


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
# public entry points
# --------------------------------------------------------------------------------------------


def from_volume(
    mask,
    spacing=None,
    coarse_vertices: int = DEFAULT_COARSE_VERTICES,
    *,
    label=None,
    particle_density: float = 1.0,
    axes: str = "xyz",
    origin=(0.0, 0.0, 0.0),
    direction=None,
    smoothing_iterations: int = DEFAULT_SMOOTHING_ITERATIONS,
    fine_vertices: int | None = None,
    match_volume: bool = True,
    seed: int = 0,
    neighbours: int = DEFAULT_NEIGHBOURS,
    support: float = DEFAULT_SUPPORT,
) -> OrganSurfaces:
    """Organ surfaces from a segmentation volume (the paper's pipeline, one call).

    Parameters
    ----------
    mask : (n0, n1, n2) bool or int array, or Volume
        Segmentation. Boolean: the organ is ``True``. Integer: the organ is ``mask == label``;
        with ``label=None`` the array must hold a single nonzero label. A :class:`Volume` (from
        :func:`read_volume`: NIfTI, DICOM series) brings its spacing, origin and direction.
    spacing : float or (3,) float
        Voxel size along the array axes ``(n0, n1, n2)`` in **metres** (CT: ~0.5e-3 to 5e-3);
        required unless ``mask`` is a Volume.
    coarse_vertices : int
        Vertex count of the coarse physics mesh (reached exactly).
    label : int, optional
        The organ's label in a labelled volume.
    particle_density : float
        The paper's rho (>= 1), see :func:`sample_particles`.
    axes : {"xyz", "zyx"}
        What the array axes are. ``"xyz"`` (NIfTI-like): ``mask[i, j, k]`` is the voxel at
        ``origin + (i, j, k) * spacing``. ``"zyx"`` (DICOM stacks, ``numpy`` images):
        ``mask[k, j, i]`` with ``spacing`` given as ``(dz, dy, dx)``. Output coordinates are always
        ``(x, y, z)``.
    origin : (3,) float
        World position (m, x y z) of the centre of voxel ``(0, 0, 0)``.
    direction : (3, 3) float, optional
        Orthonormal matrix whose column ``a`` is the world direction of array axis ``a`` (the
        rotation part of a NIfTI affine or of DICOM's ImageOrientationPatient; see
        :func:`read_volume`): voxel ``(i, j, k)`` is at ``origin + direction @ ((i, j, k) *
        spacing)``. Default: array axes along x, y, z (``axes="xyz"``) or z, y, x
        (``axes="zyx"``). Given in the array's own axis order.
    smoothing_iterations : int
        Taubin lambda/mu pairs applied to the marching-cubes surface (0: none).
    fine_vertices : int, optional
        Decimate the fine mesh to about this many vertices (quadric); default: keep all.
    match_volume : bool
        Offset the coarse vertices along their normals so that the coarse mesh encloses the
        fine mesh's volume (a chordal mesh through surface points is otherwise smaller).
    seed : int
        Seed of the particle sampling (``particle_density > 1``).
    neighbours, support : int, float
        Kernel-map neighbourhood (:func:`mjbem.surfaces.interp.kernel_map`).

    Returns
    -------
    OrganSurfaces

    Raises
    ------
    ValueError
        Empty mask, wrong dimension or dtype, bad spacing (NaN, <= 0, > :data:`MAX_VOXEL_SIZE`),
        ambiguous labels, an organ too small for ``coarse_vertices``.
    ImportError
        scikit-image or fast-simplification missing (``pip install 'mjbem[image]'``).
    """
    timings = {}
    start = time.perf_counter()
    if isinstance(mask, Volume):
        if spacing is not None:
            raise ValueError("a Volume brings its own spacing: do not pass spacing as well")
        mask, spacing, origin, direction = mask.data, mask.spacing, mask.origin, mask.direction
    elif spacing is None:
        raise ValueError("spacing (m per voxel) is required for an array mask")
    solid, spacing, origin, direction = _prepare_volume(mask, spacing, label, axes, origin, direction)
    solid = _largest_component_filled(solid)
    voxel_volume = float(solid.sum() * np.prod(spacing))
    timings["volume"] = time.perf_counter() - start

    start = time.perf_counter()
    vertices, faces = _marching_cubes(solid, spacing, origin, direction)
    vertices = taubin_smooth(vertices, faces, smoothing_iterations)
    if fine_vertices is not None:
        euler = vertices.shape[0] - faces.shape[0] // 2
        vertices, faces = _decimate(vertices, faces, _faces_for(_count("fine_vertices", fine_vertices, 4), euler))
    vertices, faces = check_surface(vertices, faces)
    timings["fine"] = time.perf_counter() - start

    surfaces = _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed,
                         {"neighbours": neighbours, "support": support}, timings)
    return dataclasses.replace(surfaces, voxel_volume=voxel_volume)


def from_mesh(
    source,
    coarse_vertices: int = DEFAULT_COARSE_VERTICES,
    *,
    scale: float = 1.0,
    particle_density: float = 1.0,
    match_volume: bool = True,
    seed: int = 0,
    neighbours: int = DEFAULT_NEIGHBOURS,
    support: float = DEFAULT_SUPPORT,
) -> OrganSurfaces:
    """Organ surfaces from a closed surface mesh the user already has.

    The mesh becomes the fine render mesh, after the safe repairs only: duplicate vertices
    merged (closer than :data:`MERGE_RTOL` times the bounding-box diagonal), faces with a
    repeated vertex and duplicate faces dropped, unused vertices dropped, winding made
    consistent and outward. Anything else is rejected.

    Parameters
    ----------
    source : str, os.PathLike or trimesh.Trimesh
        STL, OBJ or PLY file (read with trimesh), or a mesh.
    coarse_vertices : int
        Vertex count of the coarse physics mesh.
    scale : float
        Factor to metres (STL files are often in millimetres: ``scale=1e-3``).
    particle_density, match_volume, seed, neighbours, support
        As in :func:`from_volume`.

    Returns
    -------
    OrganSurfaces

    Raises
    ------
    ValueError
        The reason the mesh cannot be used: holes (with the number of boundary edges and hole
        loops), non-manifold edges, a non-orientable surface, several separate pieces,
        degenerate (zero-area) triangles, non-finite coordinates, a missing file.
    """
    timings = {}
    start = time.perf_counter()
    scale = _positive_finite("scale", scale)
    vertices, faces = _load_mesh(source)
    vertices, faces = _repair_mesh(vertices * scale, faces)
    extent = float(np.ptp(vertices, axis=0).max())
    if extent > MAX_ORGAN_EXTENT:
        warnings.warn(
            f"the mesh is {extent:.3g} m across: if its unit is millimetres pass scale=1e-3",
            stacklevel=2,
        )
    timings["fine"] = time.perf_counter() - start
    return _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed,
                     {"neighbours": neighbours, "support": support}, timings)


def _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed, kernel,
              timings) -> OrganSurfaces:
    """Coarse mesh, particles, maps and quality for a checked fine mesh."""
    coarse_vertices = _count("coarse_vertices", coarse_vertices, MIN_COARSE_VERTICES)
    _density(particle_density)
    start = time.perf_counter()
    cv, cf = remesh(vertices, faces, coarse_vertices)
    if match_volume:
        cv = _match_volume(cv, cf, signed_volume(vertices, faces))
    cv, cf = check_surface(cv, cf)
    timings["coarse"] = time.perf_counter() - start

    fine = trimesh.Trimesh(vertices, faces, process=False)
    coarse = trimesh.Trimesh(cv, cf, process=False)
    start = time.perf_counter()
    particles, pmap, rmap = _particles_and_maps(coarse, fine, particle_density, seed, kernel)
    timings["maps"] = time.perf_counter() - start
    quality = mesh_quality(cv, cf)
    if quality.min_angle_deg < MIN_ANGLE_TARGET_DEG:
        warnings.warn(
            f"coarse mesh minimum angle {quality.min_angle_deg:.1f} deg is below the target "
            f"{MIN_ANGLE_TARGET_DEG:g} deg",
            stacklevel=3,
        )
    return OrganSurfaces(
        fine=fine,
        coarse=coarse,
        particles=particles,
        particle_map=pmap,
        render_map=rmap,
        fine_quality=mesh_quality(vertices, faces),
        coarse_quality=quality,
        max_deviation=_deviation(cv, cf, vertices, faces),
        timings=timings,
    )


def _particles_and_maps(coarse, fine, particle_density, seed, kernel):
    cv, cf = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    particles = sample_particles(cv, cf, particle_density, seed=seed)
    pmap = barycentric_map(cf, particles.face, particles.barycentric, cv.shape[0])
    vn = _vertex_normals(cv, cf)
    pn = np.einsum("pk,pki->pi", particles.barycentric, vn[cf[particles.face]])
    rn = _vertex_normals(np.asarray(fine.vertices), np.asarray(fine.faces))
    rmap = kernel_map(particles.positions, np.asarray(fine.vertices),
                      particle_normals=pn, render_normals=rn, **kernel)
    return particles, pmap, rmap


# --------------------------------------------------------------------------------------------
# argument checks
# --------------------------------------------------------------------------------------------


def _positive_finite(name, value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number; got {value!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0; got {value!r}")
    return value


def _count(name, value, minimum) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer; got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}; got {value}")
    return int(value)


def _density(rho) -> float:
    rho = _positive_finite("particle_density", rho)
    if rho < 1.0:
        raise ValueError(
            f"particle_density (rho) must be >= 1 (1: the particles are the coarse vertices); got {rho}"
        )
    return rho


def _prepare_volume(mask, spacing, label, axes, origin, direction=None):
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


# --------------------------------------------------------------------------------------------
# volume -> fine mesh
# --------------------------------------------------------------------------------------------


def _largest_component_filled(solid: np.ndarray) -> np.ndarray:
    """The largest face-connected component of ``solid`` with its internal cavities filled."""
    labels, count = ndimage.label(solid, structure=_CONNECTIVITY_6)
    if count > 1:
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        solid = labels == int(np.argmax(sizes))
    return ndimage.binary_fill_holes(solid, structure=_CONNECTIVITY_6)


def _marching_cubes(solid, spacing, origin, direction=None):
    """Outward-oriented marching-cubes surface of a boolean volume (level 0.5), in metres."""
    measure = require("skimage.measure", "image")
    padded = np.pad(solid.astype(np.float32), 1)
    vertices, faces, _, _ = measure.marching_cubes(padded, level=0.5, spacing=tuple(spacing),
                                                   allow_degenerate=False)
    vertices = vertices.astype(np.float64) - spacing  # undo the padding
    if direction is not None:
        vertices = vertices @ np.asarray(direction).T
    vertices += origin
    faces = faces.astype(np.int64)
    if signed_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    return _largest_piece(vertices, faces)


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
    return _compact(vertices, faces[keep])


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


# --------------------------------------------------------------------------------------------
# medical image files (optional extra "image": nibabel, pydicom)
# --------------------------------------------------------------------------------------------

#: NIfTI spatial units to metres; "unknown" is read as millimetres (the NIfTI convention).
_NIFTI_UNITS = {"meter": 1.0, "mm": 1e-3, "micron": 1e-6, "unknown": 1e-3}
_MM = 1e-3
#: DICOM slices must be evenly spaced within this fraction of the median spacing.
SLICE_SPACING_RTOL = 0.01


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


# --------------------------------------------------------------------------------------------
# user mesh: load, safe repair, or a clear rejection
# --------------------------------------------------------------------------------------------


def _load_mesh(source):
    if isinstance(source, trimesh.Trimesh):
        return np.array(source.vertices, dtype=float), np.array(source.faces, dtype=np.int64)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"source must be a file path or a trimesh.Trimesh; got {type(source).__name__}")
    path = os.fspath(source)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file not found: {path!r}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"cannot read mesh file {path!r}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path!r} holds no triangle mesh")
    return np.array(mesh.vertices, dtype=float), np.array(mesh.faces, dtype=np.int64)


def _merge_vertices(vertices, faces):
    """Merge vertices closer than MERGE_RTOL * diagonal (lowest index kept)."""
    diagonal = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    pairs = cKDTree(vertices).query_pairs(MERGE_RTOL * max(diagonal, 1e-300), output_type="ndarray")
    if pairs.size == 0:
        return vertices, faces
    n = vertices.shape[0]
    graph = sp.coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    first = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    return vertices, first[labels][faces]


def _edge_census(faces):
    """Undirected edge usage: (edge keys, counts) and the key helper."""
    n = int(faces.max()) + 1
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    keys, counts = np.unique(key, return_counts=True)
    return keys, counts, n


def _repair_mesh(vertices, faces):
    """Safe repairs of a user mesh, or a ValueError naming what is wrong."""
    if vertices.shape[0] < 4 or faces.shape[0] < 4 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"not a closed triangle surface: {vertices.shape[0]} vertices, faces of shape {faces.shape}")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise ValueError(f"the mesh has {bad} vertices with NaN/inf coordinates")
    vertices, faces = _merge_vertices(vertices, faces)
    # Faces with a repeated vertex (collapsed by the merge) and duplicate faces add nothing.
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    faces = faces[~repeated]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    faces = faces[np.sort(first)]
    vertices, faces = _compact(vertices, faces)
    keys, counts, n = _edge_census(faces)
    problems = []
    boundary = keys[counts == 1]
    if boundary.size:
        loops = _count_loops(boundary, n)
        problems.append(
            f"the surface has holes: {boundary.size} boundary edge{'s' if boundary.size != 1 else ''} "
            "(used by one face only) in "
            f"{loops} hole loop{'s' if loops != 1 else ''}; close them (the BEM needs a closed surface)"
        )
    nonmanifold = keys[counts > 2]
    if nonmanifold.size:
        problems.append(
            f"{nonmanifold.size} non-manifold edge{'s' if nonmanifold.size != 1 else ''} (shared by "
            f"more than two faces, up to "
            f"{int(counts.max())}); first vertex pairs "
            + ", ".join(f"({k // n}, {k % n})" for k in nonmanifold[:5])
        )
    if problems:
        raise ValueError("cannot use this mesh: " + "; ".join(problems))
    pieces = _count_pieces(faces, vertices.shape[0])
    if pieces > 1:
        raise ValueError(
            f"the mesh has {pieces} separate pieces; an organ is one closed surface (keep one, e.g. "
            "the largest of trimesh.Trimesh.split())"
        )
    faces = _orient_consistently(faces)
    if signed_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    return check_surface(vertices, faces)


def _count_loops(boundary_keys, n):
    a, b = boundary_keys // n, boundary_keys % n
    nodes = np.unique(np.r_[a, b])
    graph = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return int(np.unique(labels[nodes]).size)


def _count_pieces(faces, n):
    e = faces[:, [0, 1, 1, 2]].reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return int(np.unique(labels[faces[:, 0]]).size)


def _orient_consistently(faces):
    """Flip faces so that neighbours traverse their shared edge in opposite directions.

    Breadth-first over the face adjacency (every edge of the closed manifold has two faces),
    from face 0. Raises ValueError for a non-orientable surface or faces joined only at a vertex.
    """
    nf = faces.shape[0]
    n = int(faces.max()) + 1
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    order = np.argsort(key, kind="stable")
    h1, h2 = order[0::2], order[1::2]
    f1, f2 = h1 // 3, h2 // 3
    same = tail[h1] == tail[h2]  # both faces run the edge the same way: one of them must flip
    graph = sp.coo_matrix((np.ones(f1.size, dtype=np.int8), (f1, f2)), shape=(nf, nf)).tocsr()
    visit, parent = breadth_first_order(graph, 0, directed=False, return_predecessors=True)
    if visit.size < nf:
        raise ValueError(
            f"{nf - visit.size} of {nf} faces are joined to the rest only at single vertices "
            "(non-manifold vertices); an organ is one closed manifold surface"
        )
    pair = np.minimum(f1, f2) * nf + np.maximum(f1, f2)
    sort = np.argsort(pair, kind="stable")
    child = visit[1:]
    look = np.minimum(child, parent[child]) * nf + np.maximum(child, parent[child])
    relative = same[sort[np.searchsorted(pair[sort], look)]]
    flip = np.zeros(nf, dtype=bool)
    for f, p, r in zip(child.tolist(), parent[child].tolist(), relative.tolist()):
        flip[f] = flip[p] ^ r
    fixed = np.where(flip[:, None], faces[:, ::-1], faces)
    directed = fixed.ravel() * n + fixed[:, [1, 2, 0]].ravel()
    if np.unique(directed).size != directed.size:
        raise ValueError(
            "the surface is not orientable (like a Moebius strip): no consistent outward winding exists"
        )
    return fixed


# --------------------------------------------------------------------------------------------
# mesh measures
# --------------------------------------------------------------------------------------------


def _face_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    twice_area = np.linalg.norm(n, axis=1)
    return n / np.maximum(twice_area, 1e-300)[:, None], 0.5 * twice_area


def _vertex_normals(v, f):
    fn, area = _face_normals(v, f)
    vn = np.zeros_like(v)
    np.add.at(vn, f.ravel(), np.repeat(fn * area[:, None], 3, axis=0))
    return vn / np.maximum(np.linalg.norm(vn, axis=1), 1e-300)[:, None]


def _angles(p0, p1, p2):
    """Interior angles (rad) at p0, p1, p2 of triangles given as corner arrays (..., 3)."""
    def at(x, y, z):
        u, w = y - x, z - x
        cos = np.einsum("...i,...i->...", u, w) / np.maximum(
            np.linalg.norm(u, axis=-1) * np.linalg.norm(w, axis=-1), 1e-300)
        return np.arccos(np.clip(cos, -1.0, 1.0))
    return at(p0, p1, p2), at(p1, p2, p0), at(p2, p0, p1)


def _min_angle(p0, p1, p2):
    a, b, c = _angles(p0, p1, p2)
    return np.minimum(np.minimum(a, b), c)


def mesh_quality(vertices, faces) -> MeshQuality:
    """Size and triangle quality of a closed mesh.

    Parameters
    ----------
    vertices : (n, 3) float
        Positions (m).
    faces : (f, 3) int

    Returns
    -------
    MeshQuality
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    angles = np.degrees(np.stack(_angles(p0, p1, p2), axis=1))
    per_face_min = angles.min(axis=1)
    edges = np.unique(np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    length = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    _, area = _face_normals(v, f)
    return MeshQuality(
        n_vertices=int(v.shape[0]),
        n_faces=int(f.shape[0]),
        min_angle_deg=float(per_face_min.min()),
        angle_p1_deg=float(np.percentile(per_face_min, 1)),
        max_angle_deg=float(angles.max()),
        mean_edge=float(length.mean()),
        min_edge=float(length.min()),
        max_edge=float(length.max()),
        area=float(area.sum()),
        volume=signed_volume(v, f),
        euler=int(v.shape[0] - edges.shape[0] + f.shape[0]),
    )


def _deviation(cv, cf, fv, ff) -> float:
    """Largest distance (m) from coarse vertices and face centroids to the fine surface."""
    projector = _Projector(fv, ff)
    points = np.vstack([cv, cv[cf].mean(axis=1)])
    closest, _ = projector.closest(points)
    return float(np.linalg.norm(closest - points, axis=1).max())


def _match_volume(v, f, target, rounds: int = 3):
    """Offset vertices along their normals until the enclosed volume equals ``target``."""
    v = v.copy()
    for _ in range(rounds):
        _, area = _face_normals(v, f)
        v += (target - signed_volume(v, f)) / area.sum() * _vertex_normals(v, f)
    return v


# --------------------------------------------------------------------------------------------
# particles
# --------------------------------------------------------------------------------------------


def sample_particles(vertices, faces, density: float = 1.0, *, seed: int = 0) -> ParticleSurface:
    """The particle surface on a coarse mesh at density rho (Zhu & Gu 2012, Fig. 1).

    Parameters
    ----------
    vertices : (n, 3) float
        Coarse mesh vertices (m).
    faces : (f, 3) int
        Coarse mesh triangles.
    density : float
        rho >= 1, particles per coarse vertex: ``round(rho * n)`` particles. The first ``n``
        are the coarse vertices (so at rho = 1 particle ``i`` is vertex ``i``); the remaining
        ones are chosen by farthest-point sampling (evenly spread, blue-noise like) from
        ``PARTICLE_CANDIDATES_PER_POINT`` random candidates per particle on the faces.
    seed : int
        Seed of the candidate sampling (deterministic for a given seed).

    Returns
    -------
    ParticleSurface
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    rho = _density(density)
    n = v.shape[0]
    # Coarse vertices: the first face (lowest index) that holds each vertex.
    used, corner = np.unique(f.ravel(), return_index=True)
    if used.size != n or (used != np.arange(n)).any():
        raise ValueError("every coarse vertex must belong to a face")
    face = corner // 3
    bary = np.zeros((n, 3))
    bary[np.arange(n), corner % 3] = 1.0
    positions = v.copy()
    extra = int(round(rho * n)) - n
    if extra > 0:
        cand_face, cand_bary = _random_surface_points(v, f, extra * PARTICLE_CANDIDATES_PER_POINT, seed)
        cand = np.einsum("pk,pki->pi", cand_bary, v[f[cand_face]])
        chosen = _farthest_points(cand, v, extra)
        face = np.r_[face, cand_face[chosen]]
        bary = np.vstack([bary, cand_bary[chosen]])
        positions = np.vstack([positions, cand[chosen]])
    return ParticleSurface(positions=positions, face=face, barycentric=bary, density=rho)


def _random_surface_points(v, f, count, seed):
    rng = np.random.default_rng(seed)
    _, area = _face_normals(v, f)
    face = rng.choice(f.shape[0], size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    bary = np.column_stack([1.0 - s, s * (1.0 - r2), s * r2])
    return face, bary


def _farthest_points(candidates, fixed, count):
    """Greedy farthest-point selection of ``count`` candidates, given already-placed points."""
    dist = cKDTree(fixed).query(candidates)[0]
    chosen = np.empty(count, dtype=np.int64)
    for i in range(count):
        j = int(np.argmax(dist))
        chosen[i] = j
        dist = np.minimum(dist, np.linalg.norm(candidates - candidates[j], axis=1))
    return chosen


# --------------------------------------------------------------------------------------------
# coarse mesh: decimation and isotropic remeshing onto the fine surface
# --------------------------------------------------------------------------------------------


def _faces_for(n_vertices, euler):
    """Face count of a closed triangle mesh with ``n_vertices`` and Euler characteristic."""
    return 2 * (n_vertices - euler)


def _decimate(vertices, faces, target_faces):
    """Quadric decimation (fast-simplification) to about ``target_faces``; returns a valid mesh.

    Falls back to gentler targets, and finally to the input, if the result is not a closed
    manifold (the remesher's collapses then do the rest).
    """
    if faces.shape[0] <= target_faces:
        return vertices, faces
    fs = require("fast_simplification", "mesh")
    for factor in (1, 2, 4):
        target = min(faces.shape[0], factor * target_faces)
        if target >= faces.shape[0]:
            break
        v, f = fs.simplify(np.ascontiguousarray(vertices, dtype=np.float64),
                           np.ascontiguousarray(faces, dtype=np.int32), target_count=int(target))
        v, f = _compact(np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64))
        try:
            return check_surface(v, f)
        except ValueError:
            continue
    return vertices, faces


class _Projector:
    """Closest points on a fixed triangle surface, with its interpolated vertex normals."""

    def __init__(self, vertices, faces, candidates: int = PROJECTION_CANDIDATES):
        self.faces = np.asarray(faces)
        self.triangles = np.asarray(vertices)[self.faces]
        self.tree = cKDTree(self.triangles.mean(axis=1))
        self.k = min(candidates, self.faces.shape[0])
        self.vertex_normals = _vertex_normals(np.asarray(vertices), self.faces)

    def closest(self, points):
        """Closest points (p, 3) on the surface and their triangle ids (p,)."""
        _, idx = self.tree.query(points, k=self.k)
        idx = idx.reshape(points.shape[0], self.k)
        cand = trimesh.triangles.closest_point(
            self.triangles[idx].reshape(-1, 3, 3), np.repeat(points, self.k, axis=0)
        ).reshape(points.shape[0], self.k, 3)
        best = np.argmin(((cand - points[:, None, :]) ** 2).sum(axis=2), axis=1)
        rows = np.arange(points.shape[0])
        return cand[rows, best], idx[rows, best]

    def closest_exact(self, points):
        """:meth:`closest`, exact: every triangle whose centroid lies within the candidates'
        distance plus the largest centroid-to-corner radius is checked (scipy's k-d tree; no
        spatial index from trimesh, which would need rtree)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        best, tri = self.closest(points)
        dist = np.linalg.norm(best - points, axis=1)
        centroids = self.triangles.mean(axis=1)
        reach = float(np.max(np.linalg.norm(self.triangles - centroids[:, None], axis=2)))
        for i, near in enumerate(self.tree.query_ball_point(points, dist + reach + 1e-12)):
            if len(near) <= self.k:
                continue
            near = np.asarray(near)
            cand = trimesh.triangles.closest_point(self.triangles[near],
                                                   np.repeat(points[i:i + 1], len(near), axis=0))
            j = int(np.argmin(((cand - points[i]) ** 2).sum(axis=1)))
            best[i], tri[i] = cand[j], near[j]
        return best, tri

    def project(self, points):
        """Closest points (p, 3) and the surface's unit normals there (p, 3)."""
        closest, tri = self.closest(points)
        bary = trimesh.triangles.points_to_barycentric(self.triangles[tri], closest)
        normal = np.einsum("pk,pki->pi", bary, self.vertex_normals[self.faces[tri]])
        return closest, normal / np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]


def _compact(v, f):
    """Drop unused vertices (order kept) and renumber the faces."""
    used = np.zeros(v.shape[0], dtype=bool)
    used[f.ravel()] = True
    new = np.cumsum(used) - 1
    return v[used], new[f]


def _twins(faces):
    """Twin half-edges ``(h1, h2)`` of a closed, consistently oriented manifold mesh.

    Half-edge ``h = 3 * face + slot`` runs from ``faces[face, slot]`` to the next corner;
    ``h1`` runs from the lower to the higher vertex index of its edge, ``h2`` back.
    """
    n = int(faces.max()) + 1
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    order = np.argsort(key, kind="stable")
    ha, hb = order[0::2], order[1::2]
    if (key[ha] != key[hb]).any() or (tail[ha] == tail[hb]).any():
        raise RuntimeError("internal error: the working mesh is no longer a closed oriented manifold")
    swap = tail[ha] > head[ha]
    return np.where(swap, hb, ha), np.where(swap, ha, hb)


def _edges(faces):
    """Edges of a closed mesh: twin half-edges, endpoints ``a < b``, opposite corners ``c, d``.

    Face ``h1 // 3`` is ``(a, b, c)`` and face ``h2 // 3`` is ``(b, a, d)`` up to rotation.
    """
    h1, h2 = _twins(faces)
    corner = lambda h, shift: faces[h // 3, (h % 3 + shift) % 3]  # noqa: E731
    return h1, h2, corner(h1, 0), corner(h1, 1), corner(h1, 2), corner(h2, 2)


def _split_long(v, f, lmax, limit=None):
    """Split edges longer than ``lmax`` at their midpoints (longest first, faces disjoint)."""
    h1, h2, a, b, _, _ = _edges(f)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    cand = np.flatnonzero(length > lmax)
    cand = cand[np.argsort(-length[cand], kind="stable")]
    used = np.zeros(f.shape[0], dtype=bool)
    chosen = []
    for e in cand:
        f1, f2 = h1[e] // 3, h2[e] // 3
        if used[f1] or used[f2]:
            continue
        used[f1] = used[f2] = True
        chosen.append(e)
        if limit is not None and len(chosen) >= limit:
            break
    if not chosen:
        return v, f
    chosen = np.asarray(chosen)
    mid = v.shape[0] + np.arange(chosen.size)
    out, extra = f.copy(), []
    for hs in (h1[chosen], h2[chosen]):
        fi, k = hs // 3, hs % 3
        p, q, r = f[fi, k], f[fi, (k + 1) % 3], f[fi, (k + 2) % 3]
        out[fi] = np.column_stack([p, mid, r])
        extra.append(np.column_stack([mid, q, r]))
    return np.vstack([v, 0.5 * (v[a[chosen]] + v[b[chosen]])]), np.vstack([out] + extra)


def _csr(rows, cols, n_rows, n_cols):
    m = sp.csr_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(n_rows, n_cols))
    m.sum_duplicates()
    m.sort_indices()
    return m.indptr, m.indices


def _collapse_short(v, f, lmin, lmax, limit=None):
    """Collapse edges shorter than ``lmin`` to their midpoints (shortest first).

    A collapse must keep the mesh manifold (link condition: the endpoints share exactly the two
    opposite vertices; no vertex drops below valence 3), may not create edges longer than
    ``lmax``, turn a neighbouring face by more than :data:`COLLAPSE_MAX_TURN_DEG`, or create an
    angle below :data:`COLLAPSE_MIN_ANGLE_DEG` that is worse than before. The 1-rings of the
    collapsed edges are locked for the rest of the pass, so every check sees current geometry.
    """
    n = v.shape[0]
    h1, h2, a, b, c, d = _edges(f)
    length = np.linalg.norm(v[a] - v[b], axis=1)
    cand = np.flatnonzero(length < lmin)
    cand = cand[np.argsort(length[cand], kind="stable")]
    if cand.size == 0:
        return v, f
    nb_ptr, nb_idx = _csr(np.r_[a, b], np.r_[b, a], n, n)
    vf_ptr, vf_idx = _csr(f.ravel(), np.repeat(np.arange(f.shape[0]), 3), n, f.shape[0])
    valence = np.diff(nb_ptr).astype(np.int64)
    fn, _ = _face_normals(v, f)
    cos_turn = math.cos(math.radians(COLLAPSE_MAX_TURN_DEG))
    min_angle = math.radians(COLLAPSE_MIN_ANGLE_DEG)
    v = v.copy()
    locked = np.zeros(n, dtype=bool)
    removed = np.zeros(f.shape[0], dtype=bool)
    mapping = np.arange(n)
    done = 0
    for e in cand:
        ai, bi, ci, di = a[e], b[e], c[e], d[e]
        if locked[ai] or locked[bi] or valence[ci] <= 3 or valence[di] <= 3:
            continue
        if valence[ai] + valence[bi] - 4 < 3:
            continue
        na = nb_idx[nb_ptr[ai]:nb_ptr[ai + 1]]
        nb = nb_idx[nb_ptr[bi]:nb_ptr[bi + 1]]
        if np.intersect1d(na, nb, assume_unique=True).size != 2:
            continue
        f1, f2 = h1[e] // 3, h2[e] // 3
        ring = np.union1d(vf_idx[vf_ptr[ai]:vf_ptr[ai + 1]], vf_idx[vf_ptr[bi]:vf_ptr[bi + 1]])
        ring = ring[(ring != f1) & (ring != f2)]
        mid = 0.5 * (v[ai] + v[bi])
        tri = f[ring]
        old = v[tri]
        new = np.where(((tri == ai) | (tri == bi))[..., None], mid, old)
        normal = np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])
        norm = np.linalg.norm(normal, axis=1)
        if (norm <= 0.0).any() or (np.einsum("ij,ij->i", normal / norm[:, None], fn[ring]) < cos_turn).any():
            continue
        others = np.setdiff1d(np.union1d(na, nb), [ai, bi])
        if np.linalg.norm(v[others] - mid, axis=1).max() > lmax:
            continue
        worst = _min_angle(new[:, 0], new[:, 1], new[:, 2]).min()
        if worst < min_angle and worst < _min_angle(old[:, 0], old[:, 1], old[:, 2]).min():
            continue
        v[ai] = mid
        mapping[bi] = ai
        removed[f1] = removed[f2] = True
        locked[na] = locked[nb] = True
        valence[ai] += valence[bi] - 4
        valence[ci] -= 1
        valence[di] -= 1
        done += 1
        if limit is not None and done >= limit:
            break
    if done == 0:
        return v, f
    return _compact(v, mapping[f][~removed])


def _flip_edges(v, f, mode):
    """Flip edges that reduce the valence deviation from 6 (``"valence"``) or raise the smaller
    minimum angle of their two triangles (``"angle"``), where the triangle pair is near planar."""
    h1, h2, a, b, c, d = _edges(f)
    n = v.shape[0]
    valence = np.bincount(np.r_[a, b], minlength=n).astype(np.int64)
    pa, pb, pc, pd = v[a], v[b], v[c], v[d]
    if mode == "valence":
        gain = ((valence[a] - 6) ** 2 + (valence[b] - 6) ** 2 + (valence[c] - 6) ** 2 + (valence[d] - 6) ** 2
                - (valence[a] - 7) ** 2 - (valence[b] - 7) ** 2 - (valence[c] - 5) ** 2 - (valence[d] - 5) ** 2)
        gain = gain.astype(float)
        ok = gain > 0
    else:
        old = np.minimum(_min_angle(pa, pb, pc), _min_angle(pb, pa, pd))
        gain = np.minimum(_min_angle(pa, pd, pc), _min_angle(pd, pb, pc)) - old
        ok = gain > math.radians(FLIP_MIN_GAIN_DEG)
    unit = lambda x: x / np.maximum(np.linalg.norm(x, axis=1), 1e-300)[:, None]  # noqa: E731
    dot = lambda x, y: np.einsum("ij,ij->i", x, y)  # noqa: E731
    n1, n2 = unit(np.cross(pb - pa, pc - pa)), unit(np.cross(pa - pb, pd - pb))
    n3, n4 = unit(np.cross(pd - pa, pc - pa)), unit(np.cross(pb - pd, pc - pd))
    mean = unit(n1 + n2)
    cos_max = math.cos(math.radians(FLIP_MAX_DIHEDRAL_DEG))
    ok &= (dot(n1, n2) > cos_max) & (dot(n3, n4) > cos_max)
    ok &= (dot(n3, mean) > cos_max) & (dot(n4, mean) > cos_max)
    ok &= (valence[a] > 3) & (valence[b] > 3)
    new_key = np.minimum(c, d) * n + np.maximum(c, d)
    ok &= ~np.isin(new_key, a * n + b)
    cand = np.flatnonzero(ok)
    if cand.size == 0:
        return f
    cand = cand[np.argsort(-gain[cand], kind="stable")]
    used = np.zeros(f.shape[0], dtype=bool)
    made = set()
    chosen = []
    for e in cand:
        f1, f2 = h1[e] // 3, h2[e] // 3
        ae, be, ce, de = a[e], b[e], c[e], d[e]
        if used[f1] or used[f2] or valence[ae] <= 3 or valence[be] <= 3 or new_key[e] in made:
            continue
        if mode == "valence":
            before = (valence[ae] - 6) ** 2 + (valence[be] - 6) ** 2 + (valence[ce] - 6) ** 2 + (valence[de] - 6) ** 2
            after = (valence[ae] - 7) ** 2 + (valence[be] - 7) ** 2 + (valence[ce] - 5) ** 2 + (valence[de] - 5) ** 2
            if after >= before:
                continue
        used[f1] = used[f2] = True
        made.add(int(new_key[e]))
        valence[ae] -= 1
        valence[be] -= 1
        valence[ce] += 1
        valence[de] += 1
        chosen.append(e)
    if not chosen:
        return f
    chosen = np.asarray(chosen)
    f = f.copy()
    f[h1[chosen] // 3] = np.column_stack([a[chosen], d[chosen], c[chosen]])
    f[h2[chosen] // 3] = np.column_stack([d[chosen], b[chosen], c[chosen]])
    return f


def _not_folded(v, f, normals):
    """Faces whose normal is within FOLD_DEG of the reference normals at their corners."""
    fn, _ = _face_normals(v, f)
    ref = normals[f].sum(axis=1)
    ref /= np.maximum(np.linalg.norm(ref, axis=1), 1e-300)[:, None]
    return np.einsum("ij,ij->i", fn, ref) > math.cos(math.radians(FOLD_DEG))


def _relax(v, f, projector, tangential=True):
    """Move every vertex to the mean of its neighbours (in the tangent plane of the reference
    surface), project it back onto the surface, and undo moves that fold a good face."""
    n = v.shape[0]
    _, _, a, b, _, _ = _edges(f)
    total = np.zeros((n, 3))
    np.add.at(total, a, v[b])
    np.add.at(total, b, v[a])
    delta = total / np.bincount(np.r_[a, b], minlength=n)[:, None] - v
    _, normal = projector.project(v)
    if tangential:
        delta -= np.einsum("ij,ij->i", delta, normal)[:, None] * normal
    new, new_normal = projector.project(v + delta)
    good_before = _not_folded(v, f, normal)
    for _ in range(3):
        bad = good_before & ~_not_folded(new, f, new_normal)
        if not bad.any():
            break
        back = np.unique(f[bad].ravel())
        new[back], new_normal[back] = v[back], normal[back]
    return new


def remesh(vertices, faces, n_vertices: int, *, iterations: int = REMESH_ITERATIONS,
           relax_iterations: int = RELAX_ITERATIONS):
    """Isotropic remesh of a closed surface to exactly ``n_vertices`` well-shaped triangles.

    Quadric decimation to the target face count, an untangling pass (Laplacian smoothing with
    projection, which removes the decimator's fold-overs), then Botsch-Kobbelt iterations
    (split long / collapse short edges, valence flips, tangential relaxation, projection onto
    the input surface) with the target edge length steered towards the vertex count, an exact
    count adjustment, and angle-improving flips with relaxation.

    Parameters
    ----------
    vertices : (n, 3) float
        Closed, manifold, outward input surface (m): the reference the result lies on.
    faces : (f, 3) int
    n_vertices : int
        Vertex count of the result.
    iterations, relax_iterations : int
        Remeshing and final relaxation rounds.

    Returns
    -------
    vertices : (n_vertices, 3) float
        On the input surface (m).
    faces : (2 (n_vertices - euler), 3) int
        Outward triangles; the Euler characteristic (topology) of the input is kept.
    """
    vertices, faces = check_surface(vertices, faces)
    n_vertices = _count("n_vertices", n_vertices, MIN_COARSE_VERTICES)
    euler = vertices.shape[0] - faces.shape[0] // 2  # V - E + F with E = 3F/2
    n_faces = _faces_for(n_vertices, euler)
    if n_faces < 4:
        raise ValueError(f"{n_vertices} vertices are too few for a surface with Euler characteristic {euler}")
    projector = _Projector(vertices, faces)
    _, area = _face_normals(vertices, faces)
    length = math.sqrt(4.0 * area.sum() / (math.sqrt(3.0) * n_faces))
    v, f = _decimate(vertices, faces, n_faces)
    for _ in range(UNTANGLE_ITERATIONS):
        v = _relax(v, f, projector, tangential=False)
    for _ in range(iterations):
        v, f = _split_long(v, f, SPLIT_RATIO * length)
        v, f = _collapse_short(v, f, COLLAPSE_RATIO * length, SPLIT_RATIO * length)
        f = _flip_edges(v, f, "valence")
        v = _relax(v, f, projector)
        length *= math.sqrt(v.shape[0] / n_vertices)
    for _ in range(COUNT_ADJUST_ROUNDS):
        excess = v.shape[0] - n_vertices
        if excess == 0:
            break
        if excess > 0:
            v, f = _collapse_short(v, f, np.inf, SPLIT_RATIO * length, limit=excess)
        else:
            v, f = _split_long(v, f, 0.0, limit=-excess)
        f = _flip_edges(v, f, "valence")
        v = _relax(v, f, projector)
    if v.shape[0] != n_vertices:
        raise RuntimeError(f"remeshing reached {v.shape[0]} vertices, not {n_vertices}")
    for _ in range(relax_iterations):
        f = _flip_edges(v, f, "angle")
        v = _relax(v, f, projector)
    return v, f
