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
import time
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import trimesh

from mjbem import checks
from mjbem.surfaces.interp import DEFAULT_NEIGHBOURS, DEFAULT_SUPPORT
from mjbem.surfaces.meshcheck import check_surface, held_boundary, signed_volume
from mjbem.surfaces.particles import ParticleSurface, check_density, particles_and_maps, sample_particles
from mjbem.surfaces.projector import Projector
from mjbem.surfaces.quality import MeshQuality, face_normals, mesh_quality, vertex_normals
from mjbem.surfaces.remesh import MIN_COARSE_VERTICES, decimate, faces_for, remesh
from mjbem.surfaces.repair import load_mesh, repair_mesh
from mjbem.surfaces.volume import (DEFAULT_SMOOTHING_ITERATIONS, Volume,
                                   largest_component_filled, prepare_volume, read_volume,
                                   smooth_surface, taubin_smooth)

__all__ = [
    "OrganSurfaces",
    "ParticleSurface",
    "Volume",
    "read_volume",
    "MeshQuality",
    "from_volume",
    "from_mesh",
    "from_meshes",
    "sample_particles",
    "mesh_quality",
    "remesh",
    "taubin_smooth",
    "MIN_ANGLE_TARGET_DEG",
]

#: Minimum triangle angle (degrees) the coarse mesh aims above; below it a warning is issued.
MIN_ANGLE_TARGET_DEG = 20.0

#: Default coarse vertex count: the paper's largest model (~1200 vertices).
DEFAULT_COARSE_VERTICES = 1200

#: A user mesh larger than this (m) is probably in millimetres: a warning suggests ``scale``.
MAX_ORGAN_EXTENT = 2.0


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
        Held coarse vertices: of a held region the coarse mesh conforms to (``held=`` of
        :func:`from_volume`, :func:`from_mesh`), or of an organ model (``mjbem.organ.loader``).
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
        particles, pmap, rmap = particles_and_maps(self.coarse, self.fine, particle_density, seed, kernel)
        return dataclasses.replace(self, particles=particles, particle_map=pmap, render_map=rmap)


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
    smooth: str = "taubin",
    fine_vertices: int | None = None,
    match_volume: bool = True,
    seed: int = 0,
    neighbours: int = DEFAULT_NEIGHBOURS,
    support: float = DEFAULT_SUPPORT,
    held=None,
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
        Vertex count of the coarse physics mesh (reached exactly; within ~8 % with ``held``).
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
    smooth : {"taubin", "antialias", "none"}
        How the fine render mesh is made smooth (:func:`mjbem.surfaces.volume.smooth_surface`,
        whose module notes give the method and its measured figures). ``"antialias"``: no voxel
        staircase (the mask anti-aliased by a twiced Gaussian, held at the voxel centres, before
        marching cubes; then Taubin smoothing held within 0.45 voxel of the segmentation
        boundary, a volume correction and an exact half-voxel guard): the volume is the voxel
        volume (to ~1e-5), every vertex within half a voxel of the boundary, the face normals
        2-3x closer to the true surface's than ``"taubin"``'s; ~1 s more on the shipped liver.
        ``"taubin"`` (default): marching cubes of the binary mask and unconstrained Taubin
        smoothing, how the shipped ``models/`` were built (the staircase shows as lumps); it
        stays the default while :func:`mjbem.models.load` rebuilds other resolutions of the
        shipped models through here. ``"none"``: the raw staircase. New segmentations should
        pass ``smooth="antialias"``.
    fine_vertices : int, optional
        Decimate the fine mesh to about this many vertices (quadric); default: keep all.
    match_volume : bool
        Offset the coarse vertices along their normals so that the coarse mesh encloses the
        fine mesh's volume (a chordal mesh through surface points is otherwise smaller).
    seed : int
        Seed of the particle sampling (``particle_density > 1``).
    neighbours, support : int, float
        Kernel-map neighbourhood (:func:`mjbem.surfaces.interp.kernel_map`).
    held : list of dict, optional
        The held region as a geometric rule (:func:`mjbem.surfaces.held.held_points`, in the
        output frame, m). Given, the coarse mesh *conforms* to the region's boundary on the fine
        surface (:func:`mjbem.surfaces.conform.conforming_mesh`: its edges follow the boundary
        curve, held = on it or inside), and ``fixed`` is set. The BEM then represents the clamp
        edge's singular reaction (:mod:`mjbem.bem.clamp`); a vertex mask on a plain mesh puts
        the region's edge up to half an edge off (``held_edge="auto"`` then drops the split).

    Returns
    -------
    OrganSurfaces

    Raises
    ------
    ValueError
        Empty mask, wrong dimension or dtype, bad spacing (NaN, <= 0, >
        :data:`mjbem.surfaces.volume.MAX_VOXEL_SIZE`), ambiguous labels, an organ too small for
        ``coarse_vertices``.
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
    solid, spacing, origin, direction = prepare_volume(mask, spacing, label, axes, origin, direction)
    solid = largest_component_filled(solid)
    voxel_volume = float(solid.sum() * np.prod(spacing))
    timings["volume"] = time.perf_counter() - start

    start = time.perf_counter()
    vertices, faces = smooth_surface(solid, spacing, origin, direction, smooth, smoothing_iterations)
    if fine_vertices is not None:
        euler = vertices.shape[0] - faces.shape[0] // 2
        n_fine = checks.count("fine_vertices", fine_vertices, 4)
        vertices, faces = decimate(vertices, faces, faces_for(n_fine, euler))
    vertices, faces = check_surface(vertices, faces)
    timings["fine"] = time.perf_counter() - start

    surfaces = _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed,
                         {"neighbours": neighbours, "support": support}, timings, held)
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
    held=None,
) -> OrganSurfaces:
    """Organ surfaces from a closed surface mesh the user already has.

    The mesh becomes the fine render mesh, after the safe repairs only: duplicate vertices
    merged (closer than :data:`mjbem.surfaces.repair.MERGE_RTOL` times the bounding-box
    diagonal), faces with a repeated vertex and duplicate faces dropped, unused vertices
    dropped, winding made consistent and outward (:mod:`mjbem.surfaces.repair`). Anything else
    is rejected.

    Parameters
    ----------
    source : str, os.PathLike or trimesh.Trimesh
        STL, OBJ or PLY file (read with trimesh), or a mesh.
    coarse_vertices : int
        Vertex count of the coarse physics mesh.
    scale : float
        Factor to metres (STL files are often in millimetres: ``scale=1e-3``).
    particle_density, match_volume, seed, neighbours, support, held
        As in :func:`from_volume` (``held``: a rule in the mesh's frame after ``scale``, m).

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
    scale = checks.positive("scale", scale)
    vertices, faces = load_mesh(source)
    vertices, faces = repair_mesh(vertices * scale, faces)
    extent = float(np.ptp(vertices, axis=0).max())
    if extent > MAX_ORGAN_EXTENT:
        warnings.warn(
            f"the mesh is {extent:.3g} m across: if its unit is millimetres pass scale=1e-3",
            stacklevel=2,
        )
    timings["fine"] = time.perf_counter() - start
    return _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed,
                     {"neighbours": neighbours, "support": support}, timings, held)


def from_meshes(fine_vertices, fine_faces, coarse_vertices, coarse_faces, *,
                particle_density: float = 1.0, seed: int = 0, **kernel) -> OrganSurfaces:
    """Organ surfaces from a fine and a coarse mesh taken as they are (no remeshing): both
    checked, particles sampled on the coarse mesh, the maps and the qualities.

    Parameters
    ----------
    fine_vertices : (N, 3) float
        Render mesh (m), closed, manifold, outward.
    fine_faces : (F, 3) int
    coarse_vertices : (n, 3) float
        Physics (BEM) mesh (m), closed, manifold, outward.
    coarse_faces : (f, 3) int
    particle_density, seed
        As in :func:`from_volume`.
    **kernel
        ``neighbours``, ``support``, ``order`` of :func:`mjbem.surfaces.interp.kernel_map`.

    Returns
    -------
    OrganSurfaces
    """
    fv, ff = check_surface(fine_vertices, fine_faces)
    cv, cf = check_surface(coarse_vertices, coarse_faces)
    return _surfaces(fv, ff, cv, cf, particle_density, seed, kernel, {})


def _assemble(vertices, faces, coarse_vertices, particle_density, match_volume, seed, kernel,
              timings, held=None) -> OrganSurfaces:
    """Coarse mesh (conforming to ``held``'s boundary when given), particles, maps and quality
    for a checked fine mesh."""
    coarse_vertices = checks.count("coarse_vertices", coarse_vertices, MIN_COARSE_VERTICES)
    check_density(particle_density)
    start = time.perf_counter()
    cv, cf = remesh(vertices, faces, coarse_vertices)
    fixed, along = None, None
    if held is not None:
        from mjbem.surfaces.conform import conforming_mesh
        from mjbem.surfaces.held import check_rule

        cv, cf, fixed = conforming_mesh(cv, cf, vertices, faces, check_rule(held),
                                        n_target=coarse_vertices)
        # the volume match moves the vertices along the fine surface's normal there (they lie on
        # it) and leaves those on the held region's boundary where they are, on it
        along = Projector(vertices, faces).project(cv)[1]
        along /= np.linalg.norm(along, axis=1, keepdims=True)
        along[held_boundary(cf, fixed)] = 0.0
    if match_volume:
        cv = _match_volume(cv, cf, signed_volume(vertices, faces), along)
    cv, cf = check_surface(cv, cf)
    timings["coarse"] = time.perf_counter() - start
    surfaces = _surfaces(vertices, faces, cv, cf, particle_density, seed, kernel, timings)
    surfaces = dataclasses.replace(surfaces, fixed=fixed)
    if held is None and surfaces.coarse_quality.min_angle_deg < MIN_ANGLE_TARGET_DEG:
        warnings.warn(
            f"coarse mesh minimum angle {surfaces.coarse_quality.min_angle_deg:.1f} deg is below "
            f"the target {MIN_ANGLE_TARGET_DEG:g} deg",
            stacklevel=3,
        )
    return surfaces


def _surfaces(fv, ff, cv, cf, particle_density, seed, kernel, timings) -> OrganSurfaces:
    """OrganSurfaces of two checked meshes: particles, maps (timed in ``timings["maps"]``),
    qualities and the coarse mesh's deviation from the fine one."""
    fine = trimesh.Trimesh(fv, ff, process=False)
    coarse = trimesh.Trimesh(cv, cf, process=False)
    start = time.perf_counter()
    particles, pmap, rmap = particles_and_maps(coarse, fine, particle_density, seed, kernel)
    timings["maps"] = time.perf_counter() - start
    return OrganSurfaces(
        fine=fine,
        coarse=coarse,
        particles=particles,
        particle_map=pmap,
        render_map=rmap,
        fine_quality=mesh_quality(fv, ff),
        coarse_quality=mesh_quality(cv, cf),
        max_deviation=_deviation(cv, cf, fv, ff),
        timings=timings,
    )


def _deviation(cv, cf, fv, ff) -> float:
    """Largest distance (m) from coarse vertices and face centroids to the fine surface."""
    projector = Projector(fv, ff)
    points = np.vstack([cv, cv[cf].mean(axis=1)])
    closest, _ = projector.closest(points)
    return float(np.linalg.norm(closest - points, axis=1).max())


def _match_volume(v, f, target, along=None, rounds: int = 3):
    """Offset vertices along their normals (or the unit directions ``along``, (n, 3)) until the
    enclosed volume equals ``target``."""
    v = v.copy()
    for _ in range(rounds):
        _, area = face_normals(v, f)
        direction = vertex_normals(v, f) if along is None else along
        v += (target - signed_volume(v, f)) / area.sum() * direction
    return v
