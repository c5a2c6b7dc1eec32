"""The organ benchmark (mjbem.reference.organ_patch): the problem's definition and its FEM reference.

Tolerances, and why:
- The held set of the stored coarse mesh (conforming, or the rule at its vertices) is the model's own: exact.
- Nodal forces: their sum is the 7-point integral of the traction over the loaded faces, which
  on the fine surface (1-2 mm edges, Gaussian width 20 mm) matches a 4x finer quadrature to
  1e-6 relative; the 1200-vertex coarse surface, a different polyhedron, to 2 %.
- The quick FEM reference (levels 0 and 1: uniform 600- and 1000-vertex FEM surfaces, no grading)
  is finite and converging: the change between them is below 8 % (measured 2.4 % on the kidney,
  1.3 % on the liver, at the stored coarse vertices), and the
  graded default level is within ~0.3 % of a much finer solution (docstring of
  mjbem.reference.organ_patch.reference_displacement).
- BEM at ~800 coarse vertices of the kidney against the quick reference (level 1), on the
  conforming mesh (``coarse_surface(800)``, mjbem.surfaces.conform: edges follow the held region's
  boundary, held = on it or inside by the fine surface's normals, as the FEM decides): measured
  5.3 % (5.0 % against the default level 2). On the plain vertex-held mesh
  (``conforming=False``) it is 9.0 % (9.1 %) with the traction split at the held edge: there the
  held region's edge lies up to half an edge from the true boundary (a staircase); without the
  split (the default on such an edge, ``held_edge="auto"``) 4.9 % (4.6 %). Asserted: below the
  goal's 5 % at 1200 vertices carried to 800 at first order, plus the quick reference's own
  uncertainty (the change between its levels 0 and 1, computed in the test), for the conforming
  mesh and the plain one without the split; and the plain mesh with the split at least 1.3x
  further off than the conforming one.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("tetgen")

from mjbem.reference import organ_patch as fo  # noqa: E402
from mjbem.reference.fem import relative_l2  # noqa: E402


@pytest.fixture(scope="module")
def kidney():
    return fo.OrganPatchProblem("kidney")


@pytest.fixture(scope="module")
def private_cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MJBEM_CACHE_DIR", str(tmp_path_factory.mktemp("organ-fem-cache")))
        yield


@pytest.fixture(scope="module")
def quick_solutions(kidney, private_cache):
    return {level: fo.fem_solution(kidney, 0.3, level) for level in (0, 1)}


@pytest.mark.parametrize("organ", ["liver", "kidney"])
def test_held_set_is_the_models(organ):
    from mjbem.organ.anatomy import ORGANS

    problem = fo.OrganPatchProblem(organ)
    _, _, fixed = problem.coarse_surface(conforming=ORGANS[organ].conforming)
    stored = np.zeros(len(fixed), dtype=bool)
    stored[np.asarray(problem.model.meta["fixed"]["vertices"])] = True
    np.testing.assert_array_equal(fixed, stored)
    assert 0 < fixed.sum() < len(fixed)


def _refined_resultant(problem, vertices, faces):
    """Integral of the traction over a surface, each triangle split into 4 (7-point rule each)."""
    tri = vertices[faces]
    m = 0.5 * (tri + np.roll(tri, -1, axis=1))  # mid-points of sides 01, 12, 20
    sub = [np.stack([tri[:, 0], m[:, 0], m[:, 2]], 1), np.stack([m[:, 0], tri[:, 1], m[:, 1]], 1),
           np.stack([m[:, 2], m[:, 1], tri[:, 2]], 1), np.stack([m[:, 0], m[:, 1], m[:, 2]], 1)]
    total = np.zeros(3)
    for t in sub:
        area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        points = np.einsum("qa,fak->fqk", fo._TRI_BARY, t)
        total += np.einsum("fqk,q,f->k", problem.traction(points), fo._TRI_W, area)
    return total


@pytest.mark.slow  # a 4x refined quadrature of the fine surface and the conforming coarse mesh: ~30 s
def test_nodal_forces_integrate_the_traction(kidney):
    v, f = kidney.fine_surface()
    none = np.zeros(len(v), dtype=bool)
    forces = kidney.nodal_forces(v, f, none)
    resultant = _refined_resultant(kidney, v, f)
    np.testing.assert_allclose(forces.sum(axis=0), resultant, rtol=0,
                               atol=1e-6 * np.linalg.norm(resultant))
    # A patch of peak p0 and width w on a gently curved surface: close to p0 pi w^2 d.
    flat = kidney.p0 * np.pi * kidney.width**2 * kidney.direction
    assert 0.5 < np.linalg.norm(resultant) / np.linalg.norm(flat) < 1.2
    # The coarse mesh's forces approximate the same resultant.
    cv, cf, fixed = kidney.coarse_surface()
    coarse = kidney.nodal_forces(cv, cf, np.zeros(len(cv), dtype=bool)).sum(axis=0)
    assert np.linalg.norm(coarse - resultant) < 0.02 * np.linalg.norm(resultant)
    # Held rows carry nothing; the rest is the load on the faces not entirely held.
    held_forces = kidney.nodal_forces(cv, cf, fixed)
    assert np.all(held_forces[fixed] == 0) and np.any(held_forces[~fixed] != 0)


@pytest.mark.slow  # the organ FEM at two levels and 800-vertex BEM builds: ~1-3 min on two shared cores
def test_quick_reference_is_finite_and_converging(kidney, quick_solutions):
    cv, cf, fixed = kidney.coarse_surface()
    u0, u1 = (quick_solutions[k].displacement(cv) for k in (0, 1))
    assert np.all(np.isfinite(u0)) and np.all(np.isfinite(u1))
    assert np.linalg.norm(u1[~fixed]) > 0
    change = relative_l2(u0, u1, ~fixed)
    assert change < 0.08, change
    # The coarse vertices lie on the FEM surface to within a fraction of a millimetre.
    assert quick_solutions[1].distance(cv).max() < 1e-3
    # Held vertices hardly move (the FEM's held set is the rule on its own, finer boundary).
    assert np.linalg.norm(u1[fixed]) < 0.1 * np.linalg.norm(u1[~fixed])


@pytest.mark.slow  # the organ FEM at two levels and 800-vertex BEM builds: ~1-3 min on two shared cores
def test_reference_displacement_scales_and_caches(kidney, quick_solutions):
    cv, _, _ = kidney.coarse_surface()
    u1 = fo.reference_displacement(kidney, 0.3, cv, level=1)  # from the private cache
    np.testing.assert_allclose(u1, quick_solutions[1].displacement(cv), rtol=1e-12, atol=0)
    u2 = fo.reference_displacement(kidney, 0.3, cv, 2.0e5, level=1)
    np.testing.assert_allclose(u2, u1 / 2.0e5, rtol=1e-12)
    with pytest.raises(ValueError, match="poisson_ratio"):
        fo.reference_displacement(kidney, 0.6, cv, level=0)
    with pytest.raises(ValueError, match="level"):
        fo.reference_displacement(kidney, 0.3, cv, level=99)
    with pytest.raises(ValueError, match="young_modulus"):
        fo.reference_displacement(kidney, 0.3, cv, -1.0, level=0)
    with pytest.raises(ValueError, match="points"):
        fo.reference_displacement(kidney, 0.3, cv[:, :2], level=0)


@pytest.mark.slow  # the organ FEM at two levels and 800-vertex BEM builds: ~1-3 min on two shared cores
def test_bem_on_the_kidney_against_the_quick_reference(kidney, quick_solutions):
    from mjbem.bem.operator import Compliance

    v, f, fixed = kidney.coarse_surface(800)  # conforming mesh
    forces = kidney.nodal_forces(v, f, fixed)
    u = Compliance.build(v, f, fixed, 1.0, 0.3).displacement(forces)
    error = relative_l2(u, quick_solutions[1].displacement(v), ~fixed)
    # The bound, from the goal and the reference's own uncertainty: the BEM is asked for 5 % at
    # 1200 vertices; at first order in the edge (h ~ n^-1/2) that is 5 % sqrt(1200 / 800) at
    # 800. The level-1 reference is itself off the converged one by about the change between
    # its two levels (module docstring: on the kidney level 1 is as far from level 2 as from
    # level 0), computed here. Triangle inequality: the sum.
    cv, _, cfixed = kidney.coarse_surface()
    u0, u1 = (quick_solutions[k].displacement(cv) for k in (0, 1))
    reference_change = relative_l2(u0, u1, ~cfixed)
    bound = 0.05 * np.sqrt(1200 / 800) + reference_change
    assert error < bound, (error, reference_change)
    # The plain vertex-held mesh of the same size puts the held region's edge up to half an edge
    # off the true boundary, a staircase: with the traction split made for conforming meshes it
    # is much further off (1.3x: a clear margin over the noise of one remeshing, well below the
    # gap the module docstring reports); without it (held_edge="auto" on a staircase edge,
    # mjbem.bem.operator) it meets the same bound (measured 4.9 % against the conforming 5.3 %).
    pv, pf, pfixed = kidney.coarse_surface(800, conforming=False)
    pforces = kidney.nodal_forces(pv, pf, pfixed)
    pref = quick_solutions[1].displacement(pv)
    split = Compliance.build(pv, pf, pfixed, 1.0, 0.3, held_edge="split").displacement(pforces)
    auto = Compliance.build(pv, pf, pfixed, 1.0, 0.3).displacement(pforces)
    assert relative_l2(split, pref, ~pfixed) > 1.3 * error
    assert relative_l2(auto, pref, ~pfixed) < bound


@pytest.mark.slow  # an organ's FEM at level 2, BEM builds up to ~2470 vertices: ~2 min a case
@pytest.mark.parametrize("organ, nu", [("kidney", 0.3), ("kidney", 0.5), ("liver", 0.5)])
def test_shipped_organ_converges_with_the_singular_clamp_edge(organ, nu):
    """The shipped pipeline's conforming meshes (``models.load(..., coarse_vertices=n)``) against
    the default FEM level (within ~0.5 % of finer levels; module docstring of
    mjbem.reference.organ_patch). With the clamp edge's singular reaction (mjbem.bem.clamp, the
    default on these meshes) measured on the kidney 2.0 / 1.1 % (nu 0.3) and 2.0 / 1.4 % (0.5)
    at 1191 / 2459 vertices, about half what linear traction on the same meshes gives (4.1 /
    2.8 % and 4.4 / 3.2 % on their unshifted versions); on the liver (its smooth held region)
    2.6 / 1.8 % at 1189 / 2469 for nu 0.5, its largest over nu 0.3-0.5 (0.3: 2.1 / 1.1 %).
    Asserted: the issue's targets (3 % at ~1200 vertices, 2 % at ~2500), the error falling with
    the edge at least as h^0.8 between them (measured h^1.6 and h^1.0 on the kidney, h^1.0 on
    the liver), and the linear basis at least 1.5x further off at ~2470 vertices.
    """
    from mjbem.bem.operator import Compliance

    problem = fo.OrganPatchProblem(organ)
    errors, linear, spacing = [], [], []
    for n in (1200, 2500):
        v, f, fixed = problem.coarse_surface(n)
        forces = problem.nodal_forces(v, f, fixed)
        reference = fo.reference_displacement(problem, nu, v, 1.0)
        for mode, out in (("auto", errors), ("split", linear)):
            u = Compliance.build(v, f, fixed, 1.0, nu, held_edge=mode, cache=False).displacement(forces)
            out.append(relative_l2(u, reference, ~fixed))
        spacing.append(1.0 / np.sqrt(len(v)))
    rate = np.log(errors[0] / errors[1]) / np.log(spacing[0] / spacing[1])
    assert errors[0] < 0.03 and errors[1] < 0.02, errors
    assert rate > 0.8, (rate, errors)
    assert linear[1] > 1.5 * errors[1], (linear, errors)
