"""An organ's meshes: volumes and meshes in, repair, remeshing, particles and the maps between them.

:func:`from_volume` and :func:`from_mesh` build an :class:`OrganSurfaces` (fine render mesh,
coarse physics mesh, particle surface, sparse maps); :mod:`~mjbem.surfaces.conform` builds coarse
meshes that follow a held region's boundary; :mod:`~mjbem.surfaces.meshcheck` rejects meshes the
BEM cannot use; :mod:`~mjbem.surfaces.interp` holds the barycentric and spiky-kernel maps;
:mod:`~mjbem.surfaces.shapes` the synthetic bodies of the tests and benchmarks.
"""

from mjbem.surfaces.build import (MIN_ANGLE_TARGET_DEG, MeshQuality, OrganSurfaces, ParticleSurface,
                                  Volume, from_mesh, from_volume, mesh_quality, read_volume,
                                  remesh, sample_particles, taubin_smooth)

__all__ = ["OrganSurfaces", "ParticleSurface", "Volume", "read_volume", "MeshQuality",
           "from_volume", "from_mesh", "sample_particles", "mesh_quality", "remesh",
           "taubin_smooth", "MIN_ANGLE_TARGET_DEG"]
