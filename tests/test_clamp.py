"""The clamp edge's singular traction (mjbem.bem.clamp): which faces get it, and its integrals.

Tolerances, and why:
- ``edge_faces`` is combinatorial: exact.
- The difference integrals ``int u* phi_j (phi_c^-1/2 - 1) dA`` on one triangle, from the
  module's rules (the far tensor rule, the graded near rule, Duffy's map from an end of the
  edge), against the same integrals by a rule built here independently: the graded tensor rule
  refined far past the module's (14 geometric levels, 12 points per interval, which changes
  nothing in the fourth digit when halved again). Measured: 4e-4 relative at the worst entry (a
  collocation point at an end of the edge, where ``u* ~ 1/r`` meets the edge's ``r^-1/2``), below
  1e-6 for far points. Asserted: 2e-3 of the largest entry of each block.
"""

from __future__ import annotations

import numpy as np
import pytest

from mjbem.bem import clamp
from mjbem.bem.kelvin import displacement_kernel

trimesh = pytest.importorskip("trimesh")


def test_edge_faces_are_the_held_faces_along_the_boundary():
    from mjbem.surfaces.conform import conforming_mesh

    fine = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    base = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    rule = [{"kind": "halfspace", "point": [0.015, 0.0, 0.0], "direction": [1.0, 0.0, 0.0]}]
    v, f, fixed = conforming_mesh(base.vertices, base.faces, fine.vertices, fine.faces, rule)
    corners = clamp.edge_faces(f, fixed)
    held = fixed[f].all(axis=1)
    free_edges = {(a, b) for face in f[~held] for a, b in zip(face, np.roll(face, -1))}
    boundary = [(b, a) for (a, b) in free_edges if fixed[a] and fixed[b]
                and (b, a) in {(x, y) for face in f[held] for x, y in zip(face, np.roll(face, -1))}]
    assert len(corners) > 10
    rows = {tuple(face) for face in f}
    for a, b, c in corners:
        assert fixed[[a, b, c]].all()
        assert (b, a) in free_edges                      # the edge a-b has a free face beyond
        assert (a, b, c) in rows or (b, c, a) in rows or (c, a, b) in rows   # cyclic: same face
    # every boundary edge of the region is on exactly one of them (the cap has no corners)
    assert len(corners) == len(boundary)
    none = np.zeros(len(v), dtype=bool)
    assert len(clamp.edge_faces(f, none)) == 0


def _reference(corner_xyz, points, nu):
    """The difference integrals by a graded tensor rule far finer than the module's."""
    sigma = _composite_graded(14, 12, both_ends=False)
    t = _composite_graded(14, 12, both_ends=True)
    S, T = np.meshgrid(sigma[0], t[0], indexing="ij")
    W = np.outer(sigma[1], t[1]).ravel()
    S, T = S.ravel(), T.ravel()
    s = S ** 2
    a, b, c = corner_xyz
    y = (1 - s)[:, None] * ((1 - T)[:, None] * a + T[:, None] * b) + s[:, None] * c
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
    phi = np.stack([(1 - s) * (1 - T), (1 - s) * T, s], axis=1)
    w = area * 4.0 * (1 - S) * (1 - s) * W
    out = np.zeros((len(points), 3, 3, 3))        # point, corner, l, k
    for i, x in enumerate(points):
        K = displacement_kernel(y - x, nu)          # (q, 3, 3)
        out[i] = np.einsum("qa,q,qlk->alk", phi, w, K)
    return out


def _composite_graded(levels, order, both_ends):
    x, w = np.polynomial.legendre.leggauss(order)
    x, w = 0.5 * (x + 1), 0.5 * w
    edges = np.concatenate([[0.0], 0.5 ** np.arange(levels, 0, -1)])
    edges = np.concatenate([0.5 * edges, 1 - 0.5 * edges[::-1]]) if both_ends else np.append(edges, 1.0)
    lo, hi = edges[:-1], edges[1:]
    return (lo[:, None] + (hi - lo)[:, None] * x).ravel(), ((hi - lo)[:, None] * w).ravel()


@pytest.mark.parametrize("nu", [0.3, 0.5])
def test_difference_integrals_match_an_independent_fine_rule(nu):
    a, b, c = np.array([0.0, 0.0, 0.0]), np.array([0.004, 0.0, 0.0]), np.array([0.0015, 0.003, 0.0])
    collocation = np.array([
        a, b, c,                                   # the face's corners (corner rule at a and b)
        [0.002, -0.002, 0.0],                      # a neighbour across the edge (near rule)
        [0.006, 0.001, 0.001],                     # a neighbour beyond b
        [0.02, 0.03, 0.01],                        # far
    ])
    G = np.zeros((3 * len(collocation), 9))
    clamp.add_singular_traction(collocation, np.array([[0, 1, 2]]), nu, G)
    got = G.reshape(len(collocation), 3, 3, 3).transpose(0, 2, 1, 3)     # point, corner, l, k
    want = _reference((a, b, c), collocation, nu)
    for i in range(len(collocation)):
        scale = np.abs(want[i]).max()
        assert scale > 0
        np.testing.assert_allclose(got[i], want[i], rtol=0, atol=2e-3 * scale, err_msg=f"point {i}")
