"""The BEM operator against exact solutions: Kelvin's field, rigid motions, reciprocity.

Error measure throughout: relative L2 error of the free vertices' displacement,
``|u - u_exact| / |u_exact|`` over the free rows.
"""

from functools import lru_cache

import numpy as np
import pytest

from mjbem.bem import operator as bem

from mjbem.surfaces import shapes
from mjbem.reference.manufactured import kelvin_problem

E = 1.0e5  # Pa
POISSON_RATIOS = (0.0, 0.3, 0.45, 0.49, 0.5)
FORCE = np.array([0.3, -0.5, 1.0])  # N, all components exercised
#: Point-force sources about one body length (0.1 m) from the surface.
SOURCE = {"sphere": np.array([0.03, 0.02, 0.15]), "organ": np.array([0.02, 0.03, 0.125])}
#: Refinements for the convergence fit. The organ's geodesic frequency 3 (92 vertices) is not
#: yet in the asymptotic range (its error is 10x the trend), so it starts at 5.
FREQUENCIES = {"sphere": (3, 4, 5, 7), "organ": (5, 7, 9, 11)}


def body(shape, frequency):
    """Surface and held region: the quarter of the body with the smallest x."""
    if shape == "sphere":
        vertices, faces = shapes.geodesic_sphere(frequency, radius=0.05)
    else:
        vertices, faces = shapes.organ_like(frequency, size=0.1)
    return vertices, faces, shapes.held_end(vertices)


def relative_error(u, u_exact, rows):
    return np.linalg.norm(u[rows] - u_exact[rows]) / np.linalg.norm(u_exact[rows])


@lru_cache(maxsize=None)
def kelvin_error(shape, frequency, nu):
    """(mean edge length (m), error) of the manufactured solution on one mesh."""
    vertices, faces, fixed = body(shape, frequency)
    u_exact, t_free = kelvin_problem(vertices, faces, fixed, SOURCE[shape], FORCE, E, nu)
    u, t = bem.solve_mixed(vertices, faces, fixed, u_exact, t_free, E, nu)
    assert np.isfinite(u).all() and np.isfinite(t).all()
    np.testing.assert_array_equal(u[fixed], u_exact[fixed])
    edges = vertices[faces] - vertices[np.roll(faces, 1, axis=1)]
    return np.linalg.norm(edges, axis=2).mean(), relative_error(u, u_exact, ~fixed)


#: The organ's refinements go to 1212 vertices (dense solves of 3636 unknowns, per nu): slow.
#: The sphere's (up to 492 vertices) at nu = 0.3 and at the incompressible limit keep the
#: convergence check in the fast loop; its other ratios run with the slow tests.
FAST_SPHERE_NUS = (0.3, 0.5)
SHAPE_NU = [pytest.param(shape, nu, id=f"{shape}-{nu}",
                         marks=[] if shape == "sphere" and nu in FAST_SPHERE_NUS else [pytest.mark.slow])
            for shape in ("sphere", "organ") for nu in POISSON_RATIOS]


@pytest.mark.parametrize("shape, nu", SHAPE_NU)
def test_kelvin_convergence_order(shape, nu):
    """Linear elements with smooth data converge at O(h^2). The fitted slope over four
    refinements comes out 2.0-2.2 on the sphere and above 2 on the organ (whose coarsest mesh
    is still pre-asymptotic); 1.8 leaves room for the fit's scatter but not for order 1."""
    h, err = np.array([kelvin_error(shape, m, nu) for m in FREQUENCIES[shape]]).T
    slope = np.polyfit(np.log(h), np.log(err), 1)[0]
    assert slope > 1.8, f"{shape} nu={nu}: convergence order {slope:.2f}, errors {err}"
    assert np.all(np.diff(err) < 0), f"{shape} nu={nu}: errors not decreasing: {err}"


@pytest.mark.slow  # BEM solves at 812 and 1212 vertices per nu
@pytest.mark.parametrize("nu", POISSON_RATIOS)
def test_kelvin_figures_on_organ(nu):
    """The issues' figures on the non-convex organ-like body: below 3e-3 at ~800 vertices and
    below 1.2e-3 at ~1200 (issue 12's target; issue 2 asked 1.5e-3), for every nu up to and
    including 0.5 (measured 2026-12-25: 0.94 / 1.26 / 1.54 / 1.65 / 1.68e-3 and 0.65 / 0.85 /
    1.03 / 1.10 / 1.12e-3 for nu 0 / 0.3 / 0.45 / 0.49 / 0.5)."""
    _, err_800 = kelvin_error("organ", 9, nu)  # 812 vertices
    _, err_1200 = kelvin_error("organ", 11, nu)  # 1212 vertices
    assert err_800 < 3e-3, f"nu={nu}: error {err_800:.2e} at 812 vertices (goal 3e-3)"
    assert err_1200 < 1.2e-3, f"nu={nu}: error {err_1200:.2e} at 1212 vertices (goal 1.2e-3)"


@pytest.mark.parametrize("nu", [pytest.param(0.3, marks=pytest.mark.slow), 0.5])
def test_rigid_motion_is_reproduced(nu):
    """A rigid motion (translation + infinitesimal rotation) on the held part with zero traction
    elsewhere moves the whole body rigidly, without tractions. Translations are exact by the
    rigid-body identity (round-off only); a rotation is linear in position, which linear
    elements represent exactly, but the quadrature of the kernels is not, so the rotational
    part carries the discretisation error: measured 4e-4 of the motion at 492 vertices."""
    vertices, faces, fixed = body("organ", 7)
    rotation = np.array([0.02, -0.01, 0.03])  # rad (linearised)
    translation = np.array([1e-3, -2e-3, 0.5e-3])  # m
    center = vertices.mean(axis=0)
    for motion, tol in ((translation + 0 * vertices, 1e-10), (np.cross(rotation, vertices - center), 2e-3)):
        u, t = bem.solve_mixed(vertices, faces, fixed, motion, np.zeros_like(vertices), E, nu)
        err = relative_error(u, motion, ~fixed)
        # Traction scale of the motion if it were a strain of the same size: E |u| / L.
        t_scale = E * np.abs(motion).max() / 0.1
        t_err = np.abs(t[fixed]).max() / t_scale
        assert err < tol, f"rigid motion error {err:.2e} (tolerance {tol})"
        assert t_err < 10 * tol, f"reaction of a rigid motion {t_err:.2e} of E|u|/L"


@pytest.mark.slow  # a compliance at 812 vertices, uncached
def test_compliance_reciprocity_improves_with_refinement():
    """Betti: the exact compliance of a held body is symmetric. Collocation is not a Galerkin
    method, so the discrete one is only nearly so; the asymmetry must be small (measured 0.9 %
    at 812 vertices) and shrink with refinement."""
    asym = []
    for m in (5, 9):
        vertices, faces, fixed = body("organ", m)
        C = bem.Compliance.build(vertices, faces, fixed, E, 0.45, cache=False)
        free = np.repeat(~fixed, 3)
        S = C.matrix()[np.ix_(free, free)]
        asym.append(np.linalg.norm(S - S.T) / np.linalg.norm(S))
    assert asym[1] < 0.02, f"asymmetry {asym[1]:.3%} at 812 vertices"
    assert asym[1] < asym[0], f"asymmetry does not shrink with refinement: {asym}"


@pytest.fixture(scope="module")
def compliance(tmp_path_factory):
    import os

    os.environ.setdefault("MJBEM_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
    vertices, faces, fixed = body("organ", 5)
    return bem.Compliance.build(vertices, faces, fixed, E, 0.45)


def test_compliance_matches_solve_mixed(compliance):
    """Forces f_j on free vertices are the nodal tractions f_j / a_j (lumped areas): the
    compliance must give the same displacement as the mixed solve with those tractions, to the
    float32 storage precision (1e-6 relative)."""
    rng = np.random.default_rng(3)
    n = len(compliance.vertices)
    forces = np.zeros((n, 3))
    loaded = rng.choice(compliance.free, 7, replace=False)
    forces[loaded] = rng.normal(size=(7, 3))
    areas = bem.lumped_areas(compliance.vertices, compliance.faces)
    u, _ = bem.solve_mixed(
        compliance.vertices, compliance.faces, compliance.fixed, np.zeros((n, 3)),
        forces / areas[:, None], E, 0.45,
    )
    u_c = compliance.displacement(forces)
    assert np.abs(u_c[compliance.fixed]).max() == 0.0
    np.testing.assert_allclose(u_c, u, rtol=0, atol=2e-6 * np.abs(u).max())


def test_young_modulus_rescaling_is_exact(compliance):
    rng = np.random.default_rng(4)
    forces = rng.normal(size=(len(compliance.vertices), 3))
    stiffer = compliance.with_young_modulus(4 * E)
    assert stiffer._unit is compliance._unit  # shared, not recomputed
    np.testing.assert_allclose(stiffer.displacement(forces), compliance.displacement(forces) / 4, rtol=1e-6)


def test_sparse_and_dense_forms_agree(compliance):
    rng = np.random.default_rng(5)
    n = len(compliance.vertices)
    idx = np.array([3, 40, 40, 100, int(np.flatnonzero(compliance.fixed)[0])])  # a repeat, a fixed one
    f = rng.normal(size=(len(idx), 3))
    dense = np.zeros((n, 3))
    np.add.at(dense, idx, f)
    sparse_u = compliance.displacement(f, indices=idx)
    dense_u = compliance.displacement(dense)
    np.testing.assert_allclose(sparse_u, dense_u, rtol=0, atol=1e-7 * np.abs(dense_u).max())
    # float32 accumulation: ~1e-7 relative per term, summed over 5 loaded vertices.
    reference = compliance.matrix() @ dense.ravel()
    np.testing.assert_allclose(dense_u.ravel(), reference, rtol=0, atol=1e-6 * np.abs(reference).max())


def test_displacement_at_reads_the_same_operator(compliance):
    """The displacement at a few vertices (the coupling's external loads at its contact points)
    equals the whole field's there: the same float32 operator entries, summed in another order
    (float32 rounding, 1e-6 of the largest), zero at held vertices; loads on held vertices go
    into the support in both."""
    rng = np.random.default_rng(5)
    n = len(compliance.fixed)
    idx = np.r_[rng.choice(n, 6, replace=False), np.flatnonzero(compliance.fixed)[:2]]
    f = rng.normal(size=(len(idx), 3))
    at = np.r_[rng.choice(n, 9, replace=False), np.flatnonzero(compliance.fixed)[:1]]
    whole = compliance.displacement(f, indices=idx)
    part = compliance.displacement_at(at, idx, f)
    np.testing.assert_allclose(part, whole[at], rtol=0, atol=1e-6 * np.abs(whole).max())
    assert np.all(part[-1] == 0.0)


def test_cache_is_keyed_without_young_modulus(compliance, monkeypatch):
    vertices, faces, fixed = compliance.vertices, compliance.faces, compliance.fixed
    monkeypatch.setattr(bem, "_unit_compliance", lambda *a: pytest.fail("recomputed despite cache"))
    again = bem.Compliance.build(vertices, faces, fixed, 3 * E, 0.45)
    np.testing.assert_array_equal(again._unit, compliance._unit)
    assert again.young_modulus == 3 * E
    assert isinstance(again._unit, np.memmap) and not again._unit.flags.writeable  # shared copy


def test_corrupt_cache_is_reported_and_recomputed(compliance):
    from mjbem.bem import cache

    vertices, faces, fixed = compliance.vertices, compliance.faces, compliance.fixed
    # the quarter held by a vertex mask has a staircase edge: the plain treatment, in the key
    assert not bem.held_edge_is_smooth(vertices, faces, fixed)
    key = cache.cache_key("compliance", bem.METHOD_VERSION, bem.STORAGE_VERSION, vertices, faces,
                          fixed, 0.45, "plain held edge")
    assert compliance.cache_key == key
    # The fixture maps the cached file: keep a private copy before damaging it in place.
    reference = np.array(compliance._unit)
    entry = cache.cache_dir() / key
    npy = next(entry.glob("*.npy"))
    data = bytearray(npy.read_bytes())
    data[-5] ^= 0xFF
    npy.write_bytes(bytes(data))
    with pytest.warns(cache.CacheWarning):
        rebuilt = bem.Compliance.build(vertices, faces, fixed, E, 0.45)
    np.testing.assert_array_equal(rebuilt._unit, reference)
    assert rebuilt.timings is not None  # recomputed, not loaded


def test_near_and_singular_integration_is_converged(monkeypatch):
    """Matrix entries against a reference with far stricter near-field settings: subdividing
    pairs within 2 face sizes and the 8x8 Duffy rule give entries good to ~1e-7 of the largest
    block (the 7-point rule alone on near pairs stays at ~1e-3)."""
    vertices, faces, fixed = body("organ", 4)
    H, G = bem.assemble(vertices, faces, 0.3)
    monkeypatch.setattr(bem, "NEAR_DISTANCE", 5.0)
    monkeypatch.setattr(bem, "SUBDIVISION_TARGET", 16.0)
    monkeypatch.setattr(bem, "DUFFY_ORDER", 24)
    H_ref, G_ref = bem.assemble(vertices, faces, 0.3)
    err_h = np.abs(H - H_ref).max() / np.abs(H_ref).max()
    err_g = np.abs(G - G_ref).max() / np.abs(G_ref).max()
    assert err_h < 1e-6 and err_g < 1e-6, f"H {err_h:.1e}, G {err_g:.1e}"


def test_compiled_integrals_match_numpy_kernels():
    """The fused compiled quadrature against the NumPy Kelvin kernels on one face."""
    from mjbem.bem import quadrature
    from mjbem.bem.kelvin import displacement_kernel, traction_kernel

    vertices, faces, _ = body("sphere", 2)
    n = len(vertices)
    point, face = np.array([0]), np.array([int(np.flatnonzero((faces != 0).all(axis=1))[7])])
    bary, weights = quadrature.dunavant7()
    H = np.zeros((3 * n, 3 * n))
    G = np.zeros((3 * n, 3 * n))
    surface = bem._Surface.of(vertices, faces)
    bem._integrate_pairs(surface, faces, 0.3, point, face, bary, weights, H, G)
    tri = vertices[faces[face[0]]]
    y = bary @ tri
    d = y - vertices[0]
    area, normal = surface.areas[face[0]], surface.normals[face[0]]
    for a, j in enumerate(faces[face[0]]):
        w = area * weights * bary[:, a]
        U = np.einsum("q,qlk->lk", w, displacement_kernel(d, 0.3))
        T = np.einsum("q,qlk->lk", w, traction_kernel(d, np.broadcast_to(normal, d.shape), 0.3))
        np.testing.assert_allclose(G[0:3, 3 * j : 3 * j + 3], U, rtol=1e-12)
        np.testing.assert_allclose(H[0:3, 3 * j : 3 * j + 3], T, rtol=1e-12)
