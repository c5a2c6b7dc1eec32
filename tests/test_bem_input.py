"""Bad input to the BEM's public functions fails early with a ValueError that says what is wrong."""

import numpy as np
import pytest

from mjbem.bem import operator as bem

from mjbem.surfaces import shapes

E, NU = 1.0e5, 0.45


@pytest.fixture(scope="module")
def mesh():
    vertices, faces = shapes.geodesic_sphere(3, radius=0.05)
    fixed = vertices[:, 0] < -0.03
    return vertices, faces, fixed


def solve(vertices, faces, fixed, u=None, t=None, young_modulus=E, poisson_ratio=NU):
    n = len(vertices)
    u = np.zeros((n, 3)) if u is None else u
    t = np.zeros((n, 3)) if t is None else t
    return bem.solve_mixed(vertices, faces, fixed, u, t, young_modulus, poisson_ratio)


def both(vertices, faces, fixed, **kw):
    """Every check must fire from both public entry points."""
    with pytest.raises(ValueError, match=kw["match"]):
        solve(vertices, faces, fixed)
    with pytest.raises(ValueError, match=kw["match"]):
        bem.Compliance.build(vertices, faces, fixed, E, NU, cache=False)


def test_hole(mesh):
    v, f, fixed = mesh
    both(v, f[1:], fixed, match=r"3 boundary edges")


def test_flipped_triangle(mesh):
    v, f, fixed = mesh
    f = f.copy()
    f[5] = f[5, ::-1]
    both(v, f, fixed, match=r"(?i)orient|flipped")


def test_inward(mesh):
    v, f, fixed = mesh
    both(v, f[:, ::-1], fixed, match=r"(?i)inward")


def test_non_manifold_edge(mesh):
    v, f, fixed = mesh
    # A fin: a closed tetrahedron glued along one existing edge makes that edge 4-way.
    a, b = f[0, 0], f[0, 1]
    apex = len(v)
    v2 = np.vstack([v, v[a] + [0.0, 0.0, 0.02], v[a] + [0.0, 0.02, 0.0]])
    fin = np.array([[a, b, apex], [b, a, apex + 1], [a, apex, apex + 1], [b, apex + 1, apex]])
    fixed2 = np.concatenate([fixed, [False, False]])
    both(v2, np.vstack([f, fin]), fixed2, match=r"(?i)non-manifold")


def test_degenerate_and_duplicate(mesh):
    v, f, fixed = mesh
    degenerate = f.copy()
    degenerate[0, 2] = degenerate[0, 1]
    both(v, degenerate, fixed, match=r"(?i)degenerate")
    both(v, np.vstack([f, f[:1]]), fixed, match=r"(?i)duplicate")


def test_nan_and_shapes(mesh):
    v, f, fixed = mesh
    bad = v.copy()
    bad[7, 1] = np.nan
    both(bad, f, fixed, match=r"(?i)nan|finite")
    both(v[:, :2], f, fixed, match=r"shape")
    with pytest.raises(ValueError, match=r"shape"):
        solve(v, f, fixed, u=np.zeros((3, 3)))
    u = np.zeros_like(v)
    u[np.flatnonzero(fixed)[0]] = np.inf
    with pytest.raises(ValueError, match=r"(?i)u_fixed.*(nan|finite|inf)|(nan|finite|inf).*u_fixed"):
        solve(v, f, fixed, u=u)
    t = np.zeros_like(v)
    t[np.flatnonzero(~fixed)[0]] = np.nan
    with pytest.raises(ValueError, match=r"(?i)t_free"):
        solve(v, f, fixed, t=t)
    # Rows that are not read may hold anything, NaN included.
    u = np.full_like(v, np.nan)
    u[fixed] = 0.0
    t = np.full_like(v, np.nan)
    t[~fixed] = 0.0
    out_u, out_t = solve(v, f, fixed, u=u, t=t)
    assert np.isfinite(out_u).all() and np.isfinite(out_t).all()


def test_fixed_set(mesh):
    v, f, fixed = mesh
    both(v, f, np.zeros(len(v), bool), match=r"(?i)rigid")
    both(v, f, np.ones(len(v), bool), match=r"(?i)every vertex")
    both(v, f, fixed[:-1], match=r"shape")


@pytest.mark.parametrize("young_modulus, poisson_ratio, match", [
    (E, 0.7, r"poisson_ratio.*0\.7"),
    (E, -1.0, r"poisson_ratio"),
    (E, np.nan, r"poisson_ratio"),
    (-1.0, NU, r"young_modulus"),
    (0.0, NU, r"young_modulus"),
    (np.inf, NU, r"young_modulus"),
])
def test_material(mesh, young_modulus, poisson_ratio, match):
    v, f, fixed = mesh
    with pytest.raises(ValueError, match=match):
        solve(v, f, fixed, young_modulus=young_modulus, poisson_ratio=poisson_ratio)
    with pytest.raises(ValueError, match=match):
        bem.Compliance.build(v, f, fixed, young_modulus, poisson_ratio, cache=False)


def test_runtime_forces(mesh):
    v, f, fixed = mesh
    C = bem.Compliance.build(v, f, fixed, E, NU, cache=False)
    with pytest.raises(ValueError, match=r"(?i)finite.*\[4\]"):
        C.displacement(np.array([[0.0, np.nan, 0.0]]), indices=[4])
    with pytest.raises(ValueError, match=r"shape"):
        C.displacement(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"indices"):
        C.displacement(np.zeros((1, 3)), indices=[len(v)])
    with pytest.raises(ValueError, match=r"young_modulus"):
        C.with_young_modulus(-5.0)
