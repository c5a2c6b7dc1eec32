"""The mixed Taylor-Hood P2-P1 elasticity solver (mjbem.reference.taylor_hood), up to nu = 0.5.

Tolerances, and why:
- A linear displacement field with a constant pressure is in the (isoparametric) P2-P1 space, so
  with its exact Dirichlet data and exact traction the discrete solution is exact; with volume
  quadrature of order 4 only round-off and the solver residual (MINRES to 1e-12 here) remain:
  1e-7 relative.
- A Kelvin point-force field (source outside the sphere) is smooth and exact for every nu; its
  incompressible limit (nu = 0.5) is finite. Taylor-Hood converges at about h^2.5-3 at the
  surface nodes, the same for every nu (measured on geodesic bases 3, 4, 5: nu = 0.3: 8.2e-4,
  4.6e-4, 2.5e-4; nu = 0.49: 1.2e-3, 6.4e-4, 3.4e-4; nu = 0.5: 1.25e-3, 6.6e-4, 3.4e-4),
  whereas displacement-only P2 loses accuracy towards 0.5 (2.3e-3 at nu = 0.49, base 3).
- Mixed and displacement-only P2 are different discretizations (div of P2 is not in P1): at
  nu = 0.3 they agree to within their discretization errors (measured 2.9e-4 at base 3), not to
  solver tolerance.
- MINRES (default tolerance 1e-7 on the preconditioned residual) and SuperLU on the same
  saddle-point system agree to 1e-6 (measured 1.4e-7 on a sphere at nu = 0.5).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("tetgen")

from mjbem.reference import fem as fr  # noqa: E402
from mjbem.reference.taylor_hood import solve_elasticity_mixed  # noqa: E402
from mjbem.bem.kelvin import point_force_field  # noqa: E402

SOURCE = np.array([0.09, 0.03, 0.02])
FORCE = np.array([0.3, -0.5, 0.8])


def _sphere_mesh(base):
    problem = fr.ClampPatchProblem("sphere")
    mesh, mesh1 = fr._tet_mesh(problem, 0, base_frequency=base)
    x_hold = problem.x_clamp
    return mesh, mesh1, (lambda x: x[:, 0] <= x_hold), fr.mean_edge(*problem.surface(base))


@pytest.fixture(scope="module")
def meshes():
    return {base: _sphere_mesh(base) for base in (3, 4)}


def _kelvin(nu):
    def exact_u(x):
        return point_force_field(x, np.zeros_like(x), SOURCE, FORCE, 1.0, nu)[0]

    def exact_t(x, n):
        t = point_force_field(x.reshape(-1, 3), n.reshape(-1, 3), SOURCE, FORCE, 1.0, nu)[1]
        return t.reshape(x.shape)

    return exact_u, exact_t


def _error(sol, exact_u):
    exact = exact_u(sol.facet_points.reshape(-1, 3)).reshape(sol.facet_u.shape)
    return np.linalg.norm(sol.facet_u - exact) / np.linalg.norm(exact)


@pytest.mark.parametrize("nu", [0.3, 0.5])
def test_linear_field_with_constant_pressure_is_exact(meshes, nu):
    mesh, mesh1, held, _ = meshes[3]
    young = 2.0e3
    mu = young / (2 * (1 + nu))
    gradient = np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.25, 0.05, 0.7]]) * 1e-3
    if nu == 0.5:
        gradient -= np.trace(gradient) / 3 * np.eye(3)  # incompressible: trace-free
        pressure = 37.0  # any constant: undetermined by u at nu = 0.5, fixed by the traction
    else:
        lam = young * nu / ((1 + nu) * (1 - 2 * nu))
        pressure = -lam * np.trace(gradient)
    eps = 0.5 * (gradient + gradient.T)
    sigma = 2 * mu * eps - pressure * np.eye(3)

    def field(x):
        return 1e-4 + x @ gradient.T

    sol = solve_elasticity_mixed(mesh, mesh1, young, nu, held=held, u_held=field,
                                 traction=lambda x, n: n @ sigma.T, intorder=4, solver="minres",
                                 rtol=1e-12)
    exact = field(sol.facet_points.reshape(-1, 3)).reshape(sol.facet_u.shape)
    assert np.abs(sol.facet_u - exact).max() < 1e-7 * np.abs(exact).max()
    if nu == 0.5:
        np.testing.assert_allclose(sol.meta["pressure_range"], pressure, rtol=1e-6)


@pytest.mark.parametrize("nu, max_error", [pytest.param(0.3, 6e-4, marks=pytest.mark.slow),
                                            pytest.param(0.49, 8e-4, marks=pytest.mark.slow),
                                            (0.5, 8e-4)])  # the fast loop keeps the incompressible limit
def test_kelvin_solution_converges_uniformly_in_nu(meshes, nu, max_error):
    exact_u, exact_t = _kelvin(nu)
    errors, sizes = [], []
    for base in (3, 4):
        mesh, mesh1, held, h = meshes[base]
        sol = solve_elasticity_mixed(mesh, mesh1, 1.0, nu, held=held, u_held=exact_u,
                                     traction=exact_t)
        errors.append(_error(sol, exact_u))
        sizes.append(h)
    order = np.log(errors[0] / errors[1]) / np.log(sizes[0] / sizes[1])
    assert order > 2.0, (errors, order)  # measured 2.4-2.5 for every nu
    assert errors[-1] < max_error, errors


def test_agrees_with_displacement_p2_at_moderate_nu(meshes):
    mesh, mesh1, held, _ = meshes[3]
    exact_u, exact_t = _kelvin(0.3)
    kwargs = dict(held=held, u_held=exact_u, traction=exact_t)
    mixed = solve_elasticity_mixed(mesh, mesh1, 1.0, 0.3, **kwargs)
    p2 = fr.solve_elasticity(mesh, mesh1, 1.0, 0.3, **kwargs)
    scale = np.linalg.norm(p2.facet_u)
    difference = np.linalg.norm(mixed.facet_u - p2.facet_u) / scale
    # Both within ~1e-3 of the exact field; they differ by less than either's error.
    assert difference < max(_error(mixed, exact_u), _error(p2, exact_u))
    assert difference < 5e-4
    assert mixed.meta["formulation"] == "Taylor-Hood P2-P1"


@pytest.mark.slow      # several seconds: the full run only
def test_minres_and_direct_agree():
    mesh, mesh1, held, _ = _sphere_mesh(2)
    problem = fr.ClampPatchProblem("sphere")
    kwargs = dict(held=held, traction=lambda x, n: problem.traction(x))
    direct = solve_elasticity_mixed(mesh, mesh1, 1.0, 0.5, solver="direct", **kwargs)
    iterative = solve_elasticity_mixed(mesh, mesh1, 1.0, 0.5, solver="minres", **kwargs)
    assert iterative.meta["iterations"] > 0
    np.testing.assert_allclose(iterative.facet_u, direct.facet_u, rtol=0,
                               atol=1e-6 * np.abs(direct.facet_u).max())


def test_nonpositive_nu_falls_back_and_validation(meshes):
    mesh, mesh1, held, _ = meshes[3]
    problem = fr.ClampPatchProblem("sphere")
    kwargs = dict(held=held, traction=lambda x, n: problem.traction(x))
    sol = solve_elasticity_mixed(mesh, mesh1, 1.0, 0.0, **kwargs)
    assert sol.meta["formulation"].startswith("displacement")
    for nu in (0.51, -1.0, np.nan):
        with pytest.raises(ValueError, match="poisson_ratio"):
            solve_elasticity_mixed(mesh, mesh1, 1.0, nu, **kwargs)
    with pytest.raises(ValueError, match="young_modulus"):
        solve_elasticity_mixed(mesh, mesh1, 0.0, 0.3, **kwargs)
    with pytest.raises(ValueError, match="solver"):
        solve_elasticity_mixed(mesh, mesh1, 1.0, 0.3, solver="cg", **kwargs)
