"""An organ's meshes: volumes and meshes in, repair, remeshing, particles and the maps between them.

:func:`from_volume` and :func:`from_mesh` build an :class:`OrganSurfaces` (fine render mesh,
coarse physics mesh, particle surface, sparse maps; :func:`from_meshes` from two given meshes),
in :mod:`~mjbem.surfaces.build`, from the steps of one idea each:

- :mod:`~mjbem.surfaces.volume`: NIfTI / DICOM label maps, the organ's voxels, marching cubes,
  Taubin smoothing;
- :mod:`~mjbem.surfaces.repair`: a user's mesh file, its safe repairs or a clear rejection;
- :mod:`~mjbem.surfaces.remesh`: decimation and isotropic remeshing to the coarse physics mesh;
- :mod:`~mjbem.surfaces.projector`: closest points (and normals) on the fine surface;
- :mod:`~mjbem.surfaces.particles`: the particle surface and the particle / render maps;
- :mod:`~mjbem.surfaces.quality`: normals, angles, :func:`mesh_quality`;
- :mod:`~mjbem.surfaces.interp`: the barycentric and spiky-kernel maps;
- :mod:`~mjbem.surfaces.held`: held-region rules; :mod:`~mjbem.surfaces.conform`: coarse meshes
  that follow a held region's boundary, with the conforming refinement of
  :mod:`~mjbem.surfaces.refine` (shared with the FEM references);
- :mod:`~mjbem.surfaces.meshcheck`: rejects meshes the BEM cannot use;
- :mod:`~mjbem.surfaces.shapes`: the synthetic bodies of the tests and benchmarks.
"""

from mjbem.surfaces.build import (MIN_ANGLE_TARGET_DEG, MeshQuality, OrganSurfaces, ParticleSurface,
                                  Volume, from_mesh, from_meshes, from_volume, mesh_quality,
                                  read_volume, remesh, sample_particles, taubin_smooth)

__all__ = ["OrganSurfaces", "ParticleSurface", "Volume", "read_volume", "MeshQuality",
           "from_volume", "from_mesh", "from_meshes", "sample_particles", "mesh_quality", "remesh",
           "taubin_smooth", "MIN_ANGLE_TARGET_DEG"]
