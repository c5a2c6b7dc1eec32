"""The contact FEM (mjbem.reference.contact_fem) against the exact sphere on a layer, and the
physical contact (mjbem.plugin.patch) against the contact FEM on the liver (issue 11)."""

import numpy as np
import pytest
from scipy.optimize import brentq

from mjbem.reference import contact as ref
from mjbem.reference import contact_fem as cf

pytest.importorskip("skfem")
pytest.importorskip("tetgen")


def sphere_on_halfspace(E, nu, R, d):
    """The exact frictionless sphere (not Hertz's paraboloid) on an elastic half-space, small
    strain: ``d = a/2 ln((R+a)/(R-a))``, ``F = E*/2 ((a^2+R^2) ln((R+a)/(R-a)) - 2 a R)``
    (Segedin 1957); 0.99 / 0.98 / 0.97 of Hertz at d = 0.1 / 0.2 / 0.3 R."""
    a = brentq(lambda a: 0.5 * a * np.log((R + a) / (R - a)) - d, 1e-9 * R, (1 - 1e-12) * R)
    return 0.5 * E / (1 - nu**2) * ((a * a + R * R) * np.log((R + a) / (R - a)) - 2 * a * R)


def test_gap_of_the_sphere():
    R, d = 0.004, 0.001
    press = cf.SpherePress((0.01, 0.02, 0.03), (0.0, 0.0, -2.0), R)
    assert np.allclose(press.direction, (0, 0, -1))
    site = np.asarray(press.site)
    # the site lies d inside the sphere at depth d; a point r off the axis on the tangent plane
    # by the sphere's front surface there
    assert press.gap(site, d) == pytest.approx(-d, abs=1e-15)
    r = np.array([0.0, 0.5, 1.0, 2.0, 3.9]) * 1e-3
    points = site + np.c_[r, np.zeros_like(r), np.zeros_like(r)]
    assert np.allclose(press.gap(points, d), (R - d) - np.sqrt(R**2 - r**2), atol=1e-15)
    assert press.gap(site, 0.0) == pytest.approx(0.0, abs=1e-15)  # touching at d = 0


@pytest.mark.parametrize("bad", [dict(site=(0, 0), direction=(0, 0, 1), radius=0.01),
                                 dict(site=(0, 0, 0), direction=(0, 0, 0), radius=0.01),
                                 dict(site=(0, 0, 0), direction=(0, 0, 1), radius=-1.0),
                                 dict(site=(np.nan, 0, 0), direction=(0, 0, 1), radius=0.01)])
def test_press_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        cf.SpherePress(**bad)


def _block_forces(R, depths, nu, h_contact):
    from mjbem.reference import fem

    size = (0.12, 0.12, 0.06)
    press = cf.SpherePress((0.0, 0.0, 0.03), (0.0, 0.0, -1.0), R)
    v, f = cf.block_surface(size, press, depths[-1], h_contact, 0.008)
    mesh, mesh1 = fem.p2_mesh(v, f, 0.012)
    return cf.press_forces(mesh, mesh1, nu, lambda x: x[:, 2] < -0.03 + 1e-9, press, depths)


@pytest.mark.slow
def test_block_press_matches_the_exact_sphere_on_the_layer():
    # A 5 mm sphere to d = 0.1-0.3 R on the 12 x 12 x 6 cm block bonded on its bottom (the
    # physical contact's analytic benchmark): the exact sphere's half-space force (0.99-0.97 of
    # Hertz) times Dimitriadis' layer factor. Measured 0.5 % / 0.2 % / 0.1 % off at these
    # settings (0.4 mm patch edges: 0.4 / 0.1 / 0.2 %); 1.5 % allows for the layer factor, a fit
    # for the paraboloid.
    R, nu = 0.005, 0.45
    depths = np.array([0.1, 0.2, 0.3]) * R
    forces, info = _block_forces(R, depths, nu, 0.0008)
    for d, F in zip(depths, forces):
        layer = ref.corrected_hertz(1.0, nu, R, d, 0.06) / ref.corrected_hertz(1.0, nu, R, d, 1e9)
        assert F / (sphere_on_halfspace(1.0, nu, R, d) * layer) == pytest.approx(1.0, abs=0.015)
    # the contact patch grows with the depth, about as the exact sphere's (the mortar patch is
    # counted in whole vertex areas: 25 % allowed)
    assert np.all(np.diff(info["patch_radius"]) > 0)
    for d, a in zip(depths, info["patch_radius"]):
        exact = brentq(lambda a: 0.5 * a * np.log((R + a) / (R - a)) - d, 1e-9, R * (1 - 1e-12))
        assert a == pytest.approx(exact, rel=0.25)


@pytest.mark.slow
def test_liver_reference_is_what_the_code_computes():
    # The stored table (mjbem/reference/liver_contact_fem.json) recomputed at its coarsest
    # level for one case, without the cache: the same forces to the solver's tolerance.
    stored = cf.stored_reference()
    case = next(c for c in stored["cases"] if c["level"] == 0 and c["site"] == "dome"
                and c["radius"] == 0.0025)
    fresh = cf.liver_press("dome", 0.0025, 0, use_cache=False)
    assert np.allclose(fresh["forces"], case["forces"], rtol=1e-4, atol=0)


def test_liver_reference_converged():
    # The stored reference: every site and radius at levels 0 and 1 (patch edges a third and a
    # sixth-root-two of the smallest Hertz radius), within 2 % of each other at every depth
    # (measured: within 0.8 %).
    stored = cf.stored_reference()
    levels = stored["levels"]
    assert len(levels) >= 2
    pairs = 0
    for site in ("dome", "border"):
        for R in cf.LIVER_RADII:
            found = {c["level"]: c for c in stored["cases"] if c["site"] == site and c["radius"] == R}
            assert levels[0] in found and found[levels[0]]["depths"] == list(cf.LIVER_DEPTHS[R])
            if levels[-1] in found:
                pairs += 1
                assert np.allclose(found[levels[-1]]["forces"], found[levels[0]]["forces"],
                                   rtol=0.02, atol=0)
    assert pairs == 4


@pytest.fixture(scope="module")
def liver_rows():
    """mjbem's and the contact FEM's forces per site and radius
    (:func:`mjbem.bench.contact.fem_rows`: the stored reference's finest level, the same
    press; it checks that the stored press is the sites' one)."""
    from mjbem.bench.contact import fem_rows

    return fem_rows()


def _liver_ratios(rows):
    """mjbem's force over the contact FEM's per site and radius, at every depth."""
    return {(site, R): np.asarray(forces) / fem for site, R, _, depths, forces, fem in rows}


@pytest.mark.slow
def test_liver_press_within_ten_percent_of_the_contact_fem(liver_rows):
    # Issue 11's target: the physical contact at the default resolution within 10 % of the
    # contact FEM for both radii, both sites, every depth to 3 mm (the same sphere pose on the
    # fine surface, pushed along its inward normal). Measured on the shipped mesh: -3.9 % to
    # +3.9 %. The 10 mm sphere 3 mm deep at the dome was 14 % high until the rows under the
    # apex's patch stopped pressing patches of their own (mjbem.plugin.patch.covered_rows).
    ratios = _liver_ratios(liver_rows)
    assert len(ratios) == 4
    for key, ratio in ratios.items():
        assert np.all(np.abs(ratio - 1.0) < 0.10), (key, ratio)


#: The resolutions of the convergence check: conforming meshes rebuilt from the liver's volume
#: (600, 2400) and the shipped mesh (1200, its stored resolution).
RESOLUTIONS = (600, 1200, 2400)


@pytest.fixture(scope="module")
def liver_rows_over_resolutions():
    from mjbem.bench.contact import fem_rows

    return {n: fem_rows(coarse_vertices=n) for n in RESOLUTIONS}


@pytest.mark.slow
def test_liver_press_converges_over_resolutions(liver_rows_over_resolutions):
    """Issue 11's convergence target on the liver: the same presses (both sites, both radii,
    every depth) on meshes of 600 / 1200 / 2400 coarse vertices (600 and 2400 rebuilt
    conforming to the held region, 1200 the shipped vertex-held one), each within 10 % of the
    contact FEM and within 5 % of their mean over the three (measured: 0.948-1.049 of the FEM;
    at most 2.8 % from the mean, the 10 mm sphere 3 mm deep at the dome: 1.000 / 0.969 / 0.948
    of the FEM). Before the apex was seated on the fine surface and the rows under its patch
    left out, a conforming mesh of 1181 vertices was 1.28 of the FEM there and the 601-vertex
    one 0.74 at the border."""
    ratios = {n: _liver_ratios(rows) for n, rows in liver_rows_over_resolutions.items()}
    for key in ratios[RESOLUTIONS[0]]:
        stack = np.array([ratios[n][key] for n in RESOLUTIONS])
        assert np.all(np.abs(stack - 1.0) < 0.10), (key, stack)
        mean = stack.mean(axis=0)
        assert np.all(np.abs(stack / mean - 1.0) < 0.05), (key, stack)
