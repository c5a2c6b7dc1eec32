"""MuJoCo's own tetrahedral flex on the organ benchmark (mjbem.reference.flex).

The benchmark's tables built on it (``mjbem.bench.flex``: its rows in section 1 of the report,
its hard-case runs in section 4) are checked through the quick report, in tests/test_report.py.

One small liver mesh (100 surface vertices) keeps these fast. The flex under the discrete
integrator is a linear-tetrahedron (Saint Venant-Kirchhoff) FEM relaxed in time; its steady
state must match the same mesh solved as linear P1 FEM up to the small-strain nonlinearity
(strain ~ p0 / E = 1 %, so ~1 % relative) and the steady-state tolerance.
"""

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("tetgen")

from mjbem.reference import flex  # noqa: E402
from mjbem.reference.organ_patch import OrganPatchProblem  # noqa: E402

N = 100
E, NU = 1.0e5, 0.45


@pytest.fixture(scope="module")
def problem():
    return OrganPatchProblem("liver")


@pytest.fixture(scope="module")
def result(problem):
    return flex.flex_static(problem, N, E, NU, quick=True, find_stable=False, reference=False)


@pytest.mark.slow      # several seconds: the full run only
def test_mesh_keeps_the_surface_first(problem):
    mesh = flex.flex_mesh(problem, N)
    v, _, held = problem.coarse_surface(N)
    np.testing.assert_array_equal(mesh.nodes[: len(v)], v)
    np.testing.assert_array_equal(mesh.held, held)
    assert mesh.held.any() and not mesh.held.all()
    assert mesh.volume > 0


def test_compiles_and_reaches_a_finite_steady_state(problem, result):
    assert result["bounded"] and result["settled"], result["note"]
    u = result["displacement"]
    assert u.shape == (flex.flex_mesh(problem, N).n_surface, 3)
    assert np.all(np.isfinite(u))
    assert result["step_s"] > 0 and result["steps"] > 0
    # MuJoCo's dofs are the flex nodes' positions, less the held surface nodes pinned to the world.
    mesh = flex.flex_mesh(problem, N)
    assert result["nv"] == 3 * (len(mesh.nodes) - int(mesh.held.sum())), (result["nv"], len(mesh.nodes))


def test_held_vertices_do_not_move(problem, result):
    mesh = flex.flex_mesh(problem, N)
    u = result["displacement"]
    # pinned to the world: fixed up to the 10 digits of the MJCF point text (~1e-11 m)
    assert np.abs(u[mesh.held]).max() < 1e-9
    assert np.abs(u[~mesh.held]).max() > 1e-5


def test_steady_state_is_the_same_mesh_as_linear_fem(result):
    # 1 % steady-state tolerance (quick) plus ~1 % geometric nonlinearity of SVK at 1 % strain
    assert result["p1_error"] < 0.04


def test_displacement_follows_the_patch_load(problem, result):
    mesh = flex.flex_mesh(problem, N)
    u = result["displacement"]
    f = mesh.forces
    loaded = np.linalg.norm(f, axis=1) > 0.2 * np.linalg.norm(f, axis=1).max()
    # The work done by the load is positive, and under the patch the surface moves along it.
    assert np.sum(f * u) > 0
    mean_u = u[loaded].mean(axis=0)
    cos = mean_u @ problem.direction / np.linalg.norm(mean_u)
    assert cos > 0.7


def test_poisson_half_is_run_just_below_and_said(problem):
    r = flex.flex_static(problem, N, E, 0.5, quick=True, find_stable=False, reference=False)
    assert r["mujoco_poisson"] == flex.NU_NEAR_INCOMPRESSIBLE
    assert "rejects nu=0.5" in r["note"]
    assert r["bounded"] and np.all(np.isfinite(r["displacement"]))


def test_implicitfast_is_rejected_by_mujoco(problem):
    r = flex.flex_static(problem, N, E, NU, integrator="implicitfast", quick=True,
                         find_stable=False, reference=False)
    assert not r["stable"] and "rejected by MuJoCo" in r["note"]
    assert np.all(np.isnan(r["displacement"]))


def test_explicit_euler_has_a_stability_limit(problem):
    # Euler integrates the flex elasticity explicitly: stable below about 2 / omega_max.
    mesh = flex.flex_mesh(problem, N)
    mass = flex._density(problem) * mesh.volume
    lin = flex.p1_static(mesh, E, NU, point_mass=mass / mesh.nodes.shape[0])
    xml = flex.flex_xml(mesh, E, NU, timestep=1e-3, integrator="Euler", mass=mass, damping=1e-4)
    model, data, error = flex._compile(xml)
    assert error is None
    h = flex.stable_timestep(model, data, mesh, lin, integrator="Euler", quick=True)
    bound = 2.0 / lin.omega_max
    # bisection ratio 1.5 in quick mode, and omega_max is an estimate: a factor 3 either way
    assert bound / 3 < h < 3 * bound
