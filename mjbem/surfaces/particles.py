"""The particle surface on the coarse mesh (Zhu & Gu 2012, Fig. 1) and the two sparse maps an
organ needs: coarse vertices -> particles (barycentric) and particles -> render vertices (spiky
kernel, :mod:`mjbem.surfaces.interp`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mjbem import checks
from mjbem.surfaces.interp import barycentric_map, kernel_map
from mjbem.surfaces.quality import face_normals, vertex_normals

__all__ = ["ParticleSurface", "sample_particles", "particles_and_maps", "particle_area_shares",
           "check_density",
           "PARTICLE_CANDIDATES_PER_POINT"]

#: Particle sampling: candidates per requested extra particle (farthest-point selection).
PARTICLE_CANDIDATES_PER_POINT = 8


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
    rho = check_density(density)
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
    _, area = face_normals(v, f)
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


def particles_and_maps(coarse, fine, particle_density, seed, kernel):
    cv, cf = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    particles = sample_particles(cv, cf, particle_density, seed=seed)
    pmap = barycentric_map(cf, particles.face, particles.barycentric, cv.shape[0])
    vn = vertex_normals(cv, cf)
    pn = np.einsum("pk,pki->pi", particles.barycentric, vn[cf[particles.face]])
    rn = vertex_normals(np.asarray(fine.vertices), np.asarray(fine.faces))
    rmap = kernel_map(particles.positions, np.asarray(fine.vertices),
                      particle_normals=pn, render_normals=rn, **kernel)
    return particles, pmap, rmap


def check_density(rho) -> float:
    rho = checks.positive("particle_density", rho)
    if rho < 1.0:
        raise ValueError(
            f"particle_density (rho) must be >= 1 (1: the particles are the coarse vertices); got {rho}"
        )
    return rho


def particle_area_shares(vertices, faces, B) -> np.ndarray:
    """Each particle's share of the surface area, summing to 1.

    The lumped area of each coarse vertex (a third of its faces' areas) is split among the
    particles in proportion to their barycentric weight on that vertex; vertices that no
    particle touches are left out and the shares renormalized. With particles at the coarse
    vertices (density 1) a particle's share is its vertex's lumped area.
    """
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    lumped = np.bincount(faces.reshape(-1), weights=np.repeat(face_area / 3.0, 3),
                         minlength=len(vertices))
    support = np.asarray(B.sum(axis=0)).reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_weight = np.where(support > 0, lumped / support, 0.0)
    share = B @ per_weight
    total = share.sum()
    if not total > 0:
        raise ValueError("particles carry no surface area: check their faces and barycentric coordinates")
    return share / total
