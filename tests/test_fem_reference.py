"""The FEM reference (mjbem.reference.fem) at small size: exact solutions and the benchmark's sanity.

Tolerances, and why:
- Linear displacement fields are in the isoparametric P2 space, so with their exact Dirichlet data
  and exact traction the discrete solution is the exact field; with volume quadrature of order 4
  the only error is round-off and the iterative solver's residual (1e-10): 1e-7 relative.
- A Kelvin point-force field (source outside the body) is smooth and exact: P2 converges at about
  h^3 at the surface nodes (measured 2.4 over the coarse meshes of the quick test, 2.8 over the
  finer ones of the slow one).
- The benchmark sanity checks are exact (zero on the clamp) or qualitative (load direction).
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("tetgen")

from mjbem.reference import fem as fr  # noqa: E402
from mjbem.bem import operator as bem  # noqa: E402
from mjbem.bem.kelvin import point_force_field  # noqa: E402
from mjbem.surfaces.shapes import geodesic_sphere, organ_like, organ_map  # noqa: E402


# A displacement gradient with all components non-zero (strain ~1e-3) and a translation.
GRADIENT = np.array([[1.0, 0.3, -0.2], [0.1, -0.5, 0.4], [0.25, 0.05, 0.7]]) * 1e-3
TRANSLATION = np.array([1e-4, -2e-4, 3e-4])


def _linear_field(x):
    return TRANSLATION + x @ GRADIENT.T


def _stress(young_modulus, poisson_ratio):
    lam = young_modulus * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    mu = young_modulus / (2 * (1 + poisson_ratio))
    eps = 0.5 * (GRADIENT + GRADIENT.T)
    return 2 * mu * eps + lam * np.trace(eps) * np.eye(3)


def _held_left(problem):
    x_hold = problem.x_clamp + 1e-10 * problem.size
    return lambda x: x[:, 0] <= x_hold


# --------------------------------------------------------------------------------------------
# The problem definition
# --------------------------------------------------------------------------------------------


def test_surface_map_is_the_shapes_surface():
    # The FEM places new surface points with problem.surface_map: the same analytic surface as
    # the BEM meshes of problem.surface.
    np.testing.assert_array_equal(fr.ClampPatchProblem("organ").surface_map(np.eye(3)),
                                  organ_map(np.eye(3), 0.1))
    unit, _ = geodesic_sphere(4)
    problem = fr.ClampPatchProblem("sphere")
    np.testing.assert_allclose(problem.surface_map(unit), problem.surface(4)[0], rtol=0,
                               atol=1e-15)
    vertices = fr.ClampPatchProblem("organ").surface(6)[0]
    np.testing.assert_allclose(vertices, organ_like(6, 0.1)[0])


@pytest.mark.parametrize("shape", ["sphere", "organ"])
def test_problem_fields(shape):
    problem = fr.ClampPatchProblem(shape)
    vertices, faces = problem.surface(9)
    assert vertices.shape == (812, 3) and faces.shape == (1620, 3)
    x = vertices[:, 0]
    held = problem.clamped(vertices)
    assert held.dtype == bool and held.shape == (812,)
    np.testing.assert_array_equal(held, x <= problem.x_clamp)
    assert problem.x_clamp == pytest.approx(x.min() + 0.22 * np.ptp(x), abs=3e-3 * problem.size)
    # The load centre is the far end of the body, on its surface.
    c = problem.centre
    assert c[0] == pytest.approx(x.max(), abs=3e-3 * problem.size)  # mesh sag at m = 9
    t = problem.traction(vertices)
    assert t.shape == (812, 3)
    np.testing.assert_allclose(problem.traction(c[None])[0], problem.p0 * problem.unit_direction)
    assert np.abs(t[held]).max() < 1e-4 * problem.p0  # no load on the clamp
    assert np.linalg.norm(problem.unit_direction) == pytest.approx(1.0)
    assert np.all(np.abs(problem.unit_direction) > 0.3)  # all components exercised
    # Pushing inwards at the centre: against the outward normal there (vertex normal).
    k = np.argmin(np.linalg.norm(vertices - c, axis=1))
    normal = np.zeros(3)
    for f in faces[np.any(faces == k, axis=1)]:
        a, b, cc = vertices[f]
        normal += np.cross(b - a, cc - a)
    assert normal @ problem.unit_direction < -0.5 * np.linalg.norm(normal)


def test_problem_validation():
    with pytest.raises(ValueError, match="shape"):
        fr.ClampPatchProblem("cube")
    with pytest.raises(ValueError, match="clamp_fraction"):
        fr.ClampPatchProblem("sphere", clamp_fraction=1.5)
    with pytest.raises(ValueError, match="direction"):
        fr.ClampPatchProblem("sphere", direction=(0.0, 0.0, 0.0))


@pytest.mark.parametrize("nu", [0.4999, 0.5])
def test_incompressible_limit_is_refused(nu):
    problem = fr.ClampPatchProblem("sphere")
    with pytest.raises(ValueError, match="mixed u-p"):
        fr.reference_displacement(problem, 1e5, nu, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="young_modulus"):
        fr.reference_displacement(problem, -1.0, 0.3, np.zeros((1, 3)))


@pytest.mark.parametrize("shape", ["sphere", "organ"])
def test_graded_surface_conforms_to_the_clamp(shape):
    trimesh = pytest.importorskip("trimesh")
    problem = fr.ClampPatchProblem(shape)
    vertices, faces, unit = fr.graded_surface(problem, 2, base_frequency=5)
    np.testing.assert_allclose(problem.surface_map(unit), vertices, atol=1e-15)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # No edge crosses the clamp plane: the held region is a union of whole triangles.
    g = fr._clamp_side(problem, vertices)
    edges, _ = fr.edges_of(faces)
    assert not np.any(g[edges[:, 0]] * g[edges[:, 1]] < 0)
    on_curve = g == 0
    assert on_curve.sum() > 20 and not np.any(on_curve[faces].all(axis=1))
    # Refined towards the clamp curve: the shortest edges sit there.
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    near = np.abs(vertices[edges, 0] - problem.x_clamp).min(axis=1) < 1e-3
    assert length[near].mean() < 0.5 * length[~near].mean()


@pytest.mark.parametrize("shape", ["sphere", "organ"])
def test_conforming_bem_surface(shape):
    trimesh = pytest.importorskip("trimesh")
    problem = fr.ClampPatchProblem(shape)
    plain, _ = problem.surface(7)
    vertices, faces = problem.surface(7, conforming=True)
    assert len(plain) <= len(vertices) < 1.1 * len(plain)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    held = problem.clamped(vertices)
    edges, _ = fr.edges_of(faces)
    g = fr._clamp_side(problem, vertices)
    assert not np.any(g[edges[:, 0]] * g[edges[:, 1]] < 0)
    on_curve = g == 0
    assert on_curve.sum() > 20 and np.all(held[on_curve])
    if shape == "sphere":
        np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 0.05, rtol=1e-12)


# --------------------------------------------------------------------------------------------
# Exact solutions
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape, base", [("sphere", 3), ("organ", 4)])
def test_linear_field_is_reproduced(shape, base):
    problem = fr.ClampPatchProblem(shape)
    mesh, mesh1 = fr._tet_mesh(problem, 0, base_frequency=base)
    young, nu = 2.0e3, 0.3
    sigma = _stress(young, nu)
    sol = fr.solve_elasticity(mesh, mesh1, young, nu, held=_held_left(problem),
                              u_held=_linear_field, traction=lambda x, n: n @ sigma.T,
                              solver="pcg", intorder=4)
    exact = _linear_field(sol.facet_points.reshape(-1, 3)).reshape(sol.facet_u.shape)
    scale = np.abs(exact).max()
    assert np.abs(sol.facet_u - exact).max() < 1e-7 * scale
    # Read back at points of the analytic surface: off the curved facets by dist, so the linear
    # field differs by at most |G| dist there.
    points = problem.surface(6)[0]
    error = np.linalg.norm(sol.displacement(points) - _linear_field(points), axis=1)
    bound = np.linalg.norm(GRADIENT, 2) * sol.distance(points) + 1e-7 * scale
    assert np.all(error <= bound)


def test_direct_and_iterative_solvers_agree():
    problem = fr.ClampPatchProblem("organ")
    mesh, mesh1 = fr._tet_mesh(problem, 0, base_frequency=2)
    kwargs = dict(held=_held_left(problem), traction=lambda x, n: problem.traction(x))
    direct = fr.solve_elasticity(mesh, mesh1, 1.0, 0.45, solver="direct", **kwargs)
    pcg = fr.solve_elasticity(mesh, mesh1, 1.0, 0.45, solver="pcg", **kwargs)
    assert pcg.meta["iterations"] > 0
    np.testing.assert_allclose(pcg.facet_u, direct.facet_u, rtol=0,
                               atol=1e-8 * np.abs(direct.facet_u).max())


@pytest.mark.parametrize("bases, min_order, max_error", [
    ((3, 4, 5), 2.2, 4e-4),  # measured 9.2e-4, 5.0e-4, 2.7e-4: order 2.4
    pytest.param((4, 6, 8), 2.5, 1e-4, marks=pytest.mark.slow),  # 5.0e-4, 1.6e-4, 7.5e-5: 2.8
])
def test_kelvin_solution_converges(bases, min_order, max_error):
    # A point force outside the sphere: smooth exact field; mixed conditions as in the benchmark
    # (its displacement on the clamp, its traction on the rest).
    problem = fr.ClampPatchProblem("sphere")
    young, nu = 1.0, 0.3
    source = np.array([0.09, 0.03, 0.02])
    force = np.array([0.3, -0.5, 0.8])

    def exact_u(x):
        return point_force_field(x, np.zeros_like(x), source, force, young, nu)[0]

    def exact_t(x, n):
        shape = x.shape
        t = point_force_field(x.reshape(-1, 3), n.reshape(-1, 3), source, force, young, nu)[1]
        return t.reshape(shape)

    errors, sizes = [], []
    for base in bases:
        mesh, mesh1 = fr._tet_mesh(problem, 0, base_frequency=base)
        sol = fr.solve_elasticity(mesh, mesh1, young, nu, held=_held_left(problem),
                                  u_held=exact_u, traction=exact_t)
        exact = exact_u(sol.facet_points.reshape(-1, 3)).reshape(sol.facet_u.shape)
        errors.append(np.linalg.norm(sol.facet_u - exact) / np.linalg.norm(exact))
        sizes.append(fr.mean_edge(*problem.surface(base)))
    order = np.polyfit(np.log(sizes), np.log(errors), 1)[0]
    assert order > min_order, (errors, order)
    assert errors[-1] < max_error, errors


# --------------------------------------------------------------------------------------------
# The benchmark problem at small size
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_solution(tmp_path_factory):
    """The organ benchmark on a coarse FEM mesh (~2500 tetrahedra), in a private cache."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MJBEM_CACHE_DIR", str(tmp_path_factory.mktemp("fem-cache")))
        problem = fr.ClampPatchProblem("organ")
        sol = fr.fem_solution(problem, 0.3, 0, base_frequency=4)
        yield problem, sol


def test_patch_problem_sanity(small_solution):
    problem, sol = small_solution
    points = sol.facet_points.reshape(-1, 3)
    u = sol.facet_u.reshape(-1, 3)
    assert np.all(np.isfinite(u))
    held = points[:, 0] <= problem.x_clamp + 1e-10 * problem.size
    assert held.sum() > 50 and np.all(u[held] == 0.0)
    magnitude = np.linalg.norm(u, axis=1)
    # The far end moves most, and along the load: the body is pushed, not pulled.
    assert points[np.argmax(magnitude), 0] > 0.5 * problem.centre[0]
    u_centre = sol.displacement(problem.centre[None])[0]
    assert u_centre @ problem.unit_direction > 0.5 * np.linalg.norm(u_centre)
    # Order of magnitude: 1 kPa on a 10 cm body with E = 1 Pa moves it by ~1e3 m (linear).
    assert 1e1 < magnitude.max() < 1e5


def test_reference_displacement_scales_with_modulus_and_caches(small_solution, tmp_path,
                                                              monkeypatch):
    problem, sol = small_solution
    points = problem.surface(5)[0]
    monkeypatch.setenv("MJBEM_CACHE_DIR", str(tmp_path))
    from mjbem.bem import cache

    cache.store(fr._cache_key(problem, 0.3, 0, 4),
                {"facet_points": sol.facet_points, "facet_u": sol.facet_u}, sol.meta)

    def no_solve(*args, **kwargs):
        raise AssertionError("the cached solution should have been used")

    monkeypatch.setattr(fr, "solve_fem", no_solve)
    u1 = fr.reference_displacement(problem, 1.0e5, 0.3, points, refinement=0,
                                   base_frequency=4)
    u2 = fr.reference_displacement(problem, 2.0e5, 0.3, points, refinement=0,
                                   base_frequency=4)
    np.testing.assert_array_equal(u2, u1 / 2.0)  # 1/E, exactly (a power-of-two ratio)
    np.testing.assert_allclose(u1, sol.displacement(points, 1.0e5), rtol=0, atol=0)
    # Held points are read from facets inside the clamp: zero (points within one FEM element
    # of the clamp curve may fall on a facet that straddles it).
    deep = points[:, 0] < problem.x_clamp - 0.01
    assert np.all(np.abs(u1[deep]) == 0.0)


@pytest.fixture(scope="module")
def graded_reference(tmp_path_factory):
    """The organ benchmark, nu = 0.3, on a FEM mesh graded to 1 mm edges at the clamp curve
    (base frequency 3, refinement 3: ~13k tetrahedra, ~5-20 s on 2 shared cores), in a private
    cache. Measured 0.87 % (relative L2 at the free vertices of the graded 573-vertex BEM mesh)
    from the default reference (refinement 5), on the stiff side like every coarser level."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MJBEM_CACHE_DIR", str(tmp_path_factory.mktemp("fem-cache-graded")))
        problem = fr.ClampPatchProblem("organ")
        yield problem, fr.fem_solution(problem, 0.3, 3, base_frequency=3)


def _bem_error(problem, sol, vertices, faces, nu=0.3):
    from mjbem.bem import operator as bem

    fixed = problem.clamped(vertices)
    u_bem, _ = bem.solve_mixed(vertices, faces, fixed, np.zeros_like(vertices),
                               problem.traction(vertices), 1.0, nu)
    return fr.relative_l2(u_bem, sol.displacement(vertices), ~fixed)


def test_bem_matches_fem_at_small_size(small_solution):
    problem, sol = small_solution
    vertices, faces = problem.surface(5)
    # 252 BEM vertices held at whole vertices against a coarse FEM (5 % from the converged
    # one): a loose bound (the figures are in the benchmark and the graded test below).
    assert _bem_error(problem, sol, vertices, faces) < 0.2


@pytest.mark.parametrize("shape", ["sphere", "organ"])
def test_graded_bem_surface(shape):
    trimesh = pytest.importorskip("trimesh")
    problem = fr.ClampPatchProblem(shape)
    vertices, faces = problem.surface(5, graded=True)
    if shape == "organ":
        # Grading refines a band along the clamp curve down to BEM_CLAMP_EDGE_RATIO of the base
        # edge: more vertices than the base mesh, and far fewer than refining the whole surface
        # to that edge (~ base / ratio^2); a grading that spread over the surface would pass 40 %
        # of that.
        base = len(problem.surface(5)[0])
        assert base < len(vertices) < 0.4 * base / fr.BEM_CLAMP_EDGE_RATIO**2, (base, len(vertices))
        # graded_frequency picks the base frequency whose graded mesh is nearest the count.
        for target in (812, 1212):
            f = problem.graded_frequency(target)
            gaps = {g: abs(len(problem.surface(g, graded=True)[0]) - target) for g in (f - 1, f, f + 1)}
            assert gaps[f] == min(gaps.values()), (target, gaps)
    else:
        np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 0.05, rtol=1e-12)
    with pytest.raises(ValueError, match="at least 12"):
        problem.graded_frequency(5)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    # Conforming: the held region is a union of whole triangles ending on the clamp curve.
    g = fr._clamp_side(problem, vertices)
    edges, _ = fr.edges_of(faces)
    assert not np.any(g[edges[:, 0]] * g[edges[:, 1]] < 0)
    assert (g == 0).sum() > 20 and np.all(problem.clamped(vertices)[g == 0])
    # Graded: edges at the clamp curve are about BEM_CLAMP_EDGE_RATIO of the base mesh's.
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    at_curve = (g[edges] == 0).all(axis=1)
    far = np.abs(vertices[edges, 0] - problem.x_clamp).min(axis=1) > 0.03
    ratio = length[at_curve].mean() / length[far].mean()
    assert 0.5 * fr.BEM_CLAMP_EDGE_RATIO < ratio < 1.5 * fr.BEM_CLAMP_EDGE_RATIO


@pytest.mark.slow  # the graded FEM reference (~13k tetrahedra) and two ~550-vertex BEM solves
def test_graded_bem_matches_fem(graded_reference):
    # The graded, clamp-conforming BEM mesh solves the FEM's continuum problem and resolves the
    # clamp-edge singularity. Against the default reference (refinement 5) it measured 2.9 %
    # at 573 vertices (and 2.3 % at 746, 1.7 % at 1212: the benchmark); this coarser reference
    # is 0.87 % from that one, so by the triangle inequality the error here is below 3.8 %
    # (measured 2.1 %: both are too stiff, the BEM more).
    problem, sol = graded_reference
    graded = _bem_error(problem, sol, *problem.surface(5, graded=True))
    assert graded < 0.038
    # A uniform conforming mesh of about the same size (504 vertices) resolves the clamp edge
    # poorly: measured 10.4 %, 5x the graded mesh's error (against the default reference it
    # falls at order 1-2 in h: 6.7 % at 830 vertices, 4.4 % at 1248, 2.9 % at 2604).
    uniform = _bem_error(problem, sol, *problem.surface(7, conforming=True))
    assert uniform > 3 * graded


# --------------------------------------------------------------------------------------------
# the held region's edge: split where the mesh follows it, plain on a vertex-held staircase
# --------------------------------------------------------------------------------------------


def test_held_edge_smoothness_tells_conforming_from_staircase():
    """The graded mesh conforms to the clamp plane (its held boundary turns 4-5 deg per edge):
    split; the plain mesh holds whole vertices short of it (a staircase, 40-60 deg): plain."""
    problem = fr.ClampPatchProblem("organ")
    plain = problem.surface(5)
    graded = problem.surface(5, graded=True)
    assert not bem.held_edge_is_smooth(*plain, problem.clamped(plain[0]))
    assert bem.held_edge_is_smooth(*graded, problem.clamped(graded[0]))
    with pytest.raises(ValueError, match="held_edge must be one of"):
        bem.solve_mixed(*plain, problem.clamped(plain[0]), np.zeros_like(plain[0]),
                        problem.traction(plain[0]), 1.0, 0.3, held_edge="both")


@pytest.mark.slow  # the default FEM reference on a 1212-vertex plain mesh, per nu
@pytest.mark.parametrize("nu", (0.3, 0.49))
def test_vertex_held_mesh_is_accurate_without_the_split(nu):
    """Issue 12's case: a held set given as a vertex mask on a mesh that does not follow the held
    plane (the organ-like clamp benchmark's plain mesh, 1212 vertices). The default (``auto``:
    no split on a staircase edge) is within 3 % of the converged FEM (measured 1.7 / 1.9 % at
    nu 0.3 / 0.49); the split, made for conforming meshes, is not (measured 6.8 / 6.7 %)."""
    problem = fr.ClampPatchProblem("organ")
    auto = fr.bem_vs_fem_error(problem, 11, 100e3, nu)
    split = fr.bem_vs_fem_error(problem, 11, 100e3, nu, held_edge="split")
    assert auto < 0.03, f"nu {nu}: {100 * auto:.2f} % against the FEM"
    assert split > 2 * auto, f"nu {nu}: split {100 * split:.2f} %, auto {100 * auto:.2f} %"
