"""Manufactured solutions for verifying the BEM: Kelvin's point-force field on a closed surface.

The displacement field of a point force placed outside a body is an exact elastostatic solution
in that body. On a polyhedral surface its traction is ``sigma . n_f`` with each face's own normal,
discontinuous from face to face; the nodal tractions that :func:`mjbem.bem.operator.solve_mixed` takes
are its L2 projection onto linear elements (:func:`consistent_traction`). The projection keeps
the resultant force and moment of the load exactly; sampling ``sigma . n`` at the vertices does
not, and a held body answers a moment imbalance of 1e-4 with a rigid rotation of its free end
that dominates the error of the operator itself (measured: 7e-3 instead of 1e-3 at 800 vertices).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from mjbem.bem import quadrature
from mjbem.bem.kelvin import point_force_field

__all__ = ["consistent_traction", "kelvin_problem"]


def consistent_traction(vertices, faces, loaded_faces, traction) -> np.ndarray:
    """L2 projection of a traction field onto linear elements over some faces.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    loaded_faces : (f,) bool
        Faces over which the traction is projected (the others carry none).
    traction : callable(points (m, 3), normals (m, 3)) -> (m, 3)
        The traction (Pa) at points on the faces, given each face's unit normal.

    Returns
    -------
    (n, 3) float
        Nodal tractions (Pa), zero at vertices that touch no loaded face.
    """
    tri = vertices[faces[loaded_faces]]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    normal = cross / (2 * area[:, None])
    bary, weights = quadrature.dunavant7()
    y = np.einsum("qa,fak->fqk", bary, tri)
    t = traction(y.reshape(-1, 3), np.repeat(normal, len(weights), axis=0)).reshape(y.shape)
    # Load vector b_a = integral phi_a t, and the consistent mass matrix (A / 12) (1 + delta_ab).
    load = np.einsum("f,q,qa,fqk->fak", area, weights, bary, t)
    local = (np.ones((3, 3)) + np.eye(3)) / 12.0
    f_loaded = faces[loaded_faces]
    rows = np.repeat(f_loaded, 3, axis=1).ravel()
    cols = np.tile(f_loaded, (1, 3)).ravel()
    n = len(vertices)
    mass = sparse.csr_matrix(((area[:, None, None] * local).ravel(), (rows, cols)), shape=(n, n))
    b = np.zeros((n, 3))
    np.add.at(b, f_loaded.ravel(), load.reshape(-1, 3))
    nodes = np.unique(f_loaded)
    out = np.zeros((n, 3))
    out[nodes] = spsolve(mass[nodes][:, nodes].tocsc(), b[nodes]).reshape(-1, 3)
    return out


def kelvin_problem(vertices, faces, fixed, source, force, young_modulus, poisson_ratio):
    """Boundary data of Kelvin's field for :func:`mjbem.bem.operator.solve_mixed`.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    fixed : (n,) bool
    source : (3,) float
        Point force location, outside the body (m).
    force : (3,) float
        Point force (N).
    young_modulus, poisson_ratio : float

    Returns
    -------
    u_exact : (n, 3) float
        Exact displacement at the vertices (m): ``u_fixed``, and the reference for free rows.
    t_free : (n, 3) float
        Nodal tractions (Pa) on the faces that are not held (all three vertices fixed): the
        rows of free vertices and of fixed vertices on the edge of the held region.
    """
    def traction(points, normals):
        return point_force_field(points, normals, source, force, young_modulus, poisson_ratio)[1]

    u_exact, _ = point_force_field(
        vertices, np.zeros_like(vertices), source, force, young_modulus, poisson_ratio
    )
    held = np.asarray(fixed)[faces].all(axis=1)
    return u_exact, consistent_traction(vertices, faces, ~held, traction)
